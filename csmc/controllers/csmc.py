"""Consensus-based sliding-mode controller of Lin and Chen (Eq. 10, 12-20)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from csmc.controllers.base import CommandLimits, FollowerController, NeighbourMessage, Vec3, check_gains, valid_gain
from csmc.graph import Topology
from csmc.types import Pose2D


@dataclass(frozen=True, slots=True)
class SlidingModeGains:
    """Gains of Eq. 12-20, shared by CSMC and the SMC baseline (docs/core.md, Gains, says how chosen).

    c: the sliding-surface weights C_i = diag(c_x, c_y, c_theta) (s); 1/c is the error rate.
    k: switching gain K of Eq. 17-18; delta: boundary layer of Eq. 17-18.
    epsilon: dead zone of the bounded integral (Eq. 20); i_max: its saturation bound, a
    parameter of its own (the paper reuses K for it).
    """

    c: Vec3 = (0.5, 0.5, 0.5)
    k: float = 0.05
    delta: float = 0.05
    epsilon: float = 0.005
    i_max: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "c", tuple(self.c))  # YAML gives a list
        if len(self.c) != 3 or not all(map(valid_gain, self.c)):
            raise ValueError(f"gains.c: expected three finite positive weights (c_x, c_y, c_theta), got {self.c}")
        check_gains(self, ("k", "delta", "i_max"), ("epsilon",))


def g_term(m: NeighbourMessage, c: Vec3) -> Vec3:
    """The bracket of Eq. 14-16 before -u: (omega_f e_fy, -omega_f e_fx, 0) + v'_d + e_f / c."""
    ex, ey, eth = m.e_f
    w = m.omega_f
    vx, vy, vw = m.v_d_prime
    return (w * ey + vx + ex / c[0], -w * ex + vy + ey / c[1], vw + eth / c[2])


class CSMC(FollowerController):
    """Follower i of the consensus-based sliding-mode controller."""

    name = "csmc"

    def __init__(
        self,
        index: int,
        topology: Topology,
        limits: CommandLimits,
        dt: float,
        gains: SlidingModeGains | None = None,
        sensor_offset: Pose2D | None = None,
    ) -> None:
        super().__init__(index, topology, limits, dt, sensor_offset)
        self.gains = gains or SlidingModeGains()
        self.integral = [0.0, 0.0, 0.0]
        self.sigma: Vec3 = (0.0, 0.0, 0.0)
        self.e_c: Vec3 = (0.0, 0.0, 0.0)

    def _consensus_error(self, own: NeighbourMessage, peers: Mapping[int, NeighbourMessage]) -> Vec3:
        """Row i of e_c = (L_ff kron I3) e_f (Eq. 10): D_i e_f,i - sum_j a_ij e_f,j."""
        d = self.in_degree
        ex, ey, eth = (d * e for e in own.e_f)
        for j, m in peers.items():
            a = self.weights[j]
            ex -= a * m.e_f[0]
            ey -= a * m.e_f[1]
            eth -= a * m.e_f[2]
        return (ex, ey, eth)

    def _neighbour_sum(self, peers: Mapping[int, NeighbourMessage]) -> Vec3:
        """sum_j a_ij (g_j - u_j) of Eq. 14-16, with u_j the neighbour's last controller output."""
        c = self.gains.c
        sx = sy = sw = 0.0
        for j, m in peers.items():
            a = self.weights[j]
            gx, gy, gw = g_term(m, c)
            sx += a * (gx - m.u[0])
            sy += a * (gy - m.u[1])
            sw += a * (gw - m.u[2])
        return (sx, sy, sw)

    def _control(self, own: NeighbourMessage, peers: Mapping[int, NeighbourMessage]) -> Vec3:
        gains, d = self.gains, self.in_degree
        e_c = self._consensus_error(own, peers)
        g = g_term(own, gains.c)
        n = self._neighbour_sum(peers)
        integral, c, eps, i_max = self.integral, gains.c, gains.epsilon, gains.i_max
        kd, delta = gains.k / d, gains.delta
        sigma = [0.0, 0.0, 0.0]
        u = [0.0, 0.0, 0.0]
        for k in range(3):
            ek = e_c[k]
            if abs(ek) < eps:  # Eq. 20: dead zone, then saturation at +-i_max
                integral[k] = 0.0
            else:
                integral[k] = min(max(integral[k] + ek * self.dt, -i_max), i_max)
            sk = c[k] * ek + integral[k]  # Eq. 12
            sigma[k] = sk
            u[k] = g[k] - n[k] / d + kd * sk / (abs(sk) + delta)  # Eq. 14-16, 18, 19
        self.e_c, self.sigma = e_c, tuple(sigma)
        return (u[0], u[1], u[2])
