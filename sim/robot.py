"""One URDF Mecanum robot in PyBullet: body-twist commands through IK to hub motors, truth and odometry reads."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet as p

from csmc.kinematics import WHEELS, MecanumGeometry, encoder_twist, integrate_twist
from csmc.robot_description import LIDAR_LINK
from csmc.scenario import RobotSpec
from csmc.types import LaserScan, Pose2D, RobotState, Twist2D, wrap_angle
from sim.window import WindowClosed, check_window
from sim.world import BODY, MASKS, ROLLER

HUB_JOINTS = tuple(f"wheel_{w}_joint" for w in WHEELS)
# Polyurethane rollers; Bullet multiplies the two bodies' coefficients, and the ground has 1.0,
# so 0.8 is the tyre-floor friction of a PU roller on sealed concrete.
ROLLER_FRICTION = 0.8
# rad/s: Bullet caps every joint of a multibody at 100 rad/s by default, which the free rollers reach strafing
# at 0.85 m/s (sqrt(2) v / 0.012 m) and so lost strafing speed at the faster wheel speeds the motors allow; the
# hubs' no-load 34.5 rad/s spins them to about 163 rad/s, and the cap stays as Bullet's guard against a solve
# that diverges
JOINT_SPEED_CAP = 1000.0


def yaw_of(q: tuple[float, float, float, float]) -> float:
    """Heading of a quaternion (x, y, z, w) about world z."""
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class PyBulletRobot:
    """A follower in the PyBullet world; the backend steps physics and refreshes odometry and scans."""

    def __init__(
        self,
        cid: int,
        name: str,
        urdf: Path,
        start: Pose2D,
        spawn_height: float,
        geometry: MecanumGeometry,
        spec: RobotSpec,
        rng_actuator: np.random.Generator,
        rng_odometry: np.random.Generator,
        source: Path | None = None,
        gui: bool = False,
    ) -> None:
        """`urdf` is the file PyBullet loads (the fused copy); errors name `source`, the user's own file.
        With `gui`, a call failing because the user closed the window raises sim.window.WindowClosed."""
        source = source or urdf
        self.name = name
        self._cid = cid
        self._gui = gui
        self.geometry = geometry
        self.max_wheel_speed = spec.max_wheel_speed
        self.actuator_noise = spec.actuator_noise
        self.odometry_noise = spec.odometry_noise
        self._rng_act = rng_actuator
        self._rng_odo = rng_odometry
        try:
            self.body = p.loadURDF(
                str(urdf),
                (start.x, start.y, spawn_height),
                (0.0, 0.0, 0.0, 1.0),  # yaw 0 until _planar_reach() has measured the body; then the start's heading
                # the URDF's inertias; by default pybullet recomputes them from the collision shapes,
                # which gives the shapeless hubs 5e-8 kg m^2 instead of 1.2e-5
                flags=p.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=cid,
            )
        except p.error as exc:
            raise ValueError(
                f"{source}: pybullet cannot load it ({exc}); expected a URDF whose links, joints and meshes it reads "
                "(pybullet prints the reason above)"
            ) from None
        info = [
            p.getJointInfo(self.body, j, physicsClientId=cid)
            for j in range(p.getNumJoints(self.body, physicsClientId=cid))
        ]
        names = {i[1].decode(): i[0] for i in info}
        links = {i[12].decode(): i[0] for i in info}
        missing = [j for j in HUB_JOINTS if j not in names] + ([LIDAR_LINK] if LIDAR_LINK not in links else [])
        if missing:
            raise ValueError(f"{source}: expected joints/links {', '.join(missing)} in the robot description")
        self.hubs = [names[j] for j in HUB_JOINTS]
        self.lidar_link = links[LIDAR_LINK]
        self.rollers = [i[0] for i in info if i[2] == p.JOINT_REVOLUTE and i[0] not in self.hubs]
        self.wheel_torque = [info[j][10] for j in self.hubs]  # URDF <limit effort>, N m
        if not all(0 < t < math.inf for t in self.wheel_torque):  # NaN fails every comparison, so it is refused too
            raise ValueError(
                f"{source}: expected a positive, finite <limit effort> on the hub joints, got {self.wheel_torque}"
            )
        # URDF <limit velocity>, rad/s: the motor's no-load speed; 0 is none, so the hubs that have one bound all
        speeds = [info[j][11] for j in self.hubs]
        if not all(v >= 0 for v in speeds):  # pybullet keeps a negative one, which "0 is none" would read as none
            raise ValueError(f"{source}: expected a <limit velocity> >= 0 on the hub joints (0: none), got {speeds}")
        self.wheel_cap = min((v for v in speeds if v > 0), default=math.inf)  # no hub target beyond it, noise included
        # pybullet reads and places the base by its inertial frame (a non-diagonal <inertia> turns it to the
        # principal axes): only where that frame is base_link's own are poses, twists and yaw base_link's
        local, turn = p.getDynamicsInfo(self.body, -1, physicsClientId=cid)[3:5]
        if max(abs(v) for v in local) > 1e-9:
            raise ValueError(f"{source}: expected base_link's inertial origin at the link origin, got {local}")
        if 2.0 * math.acos(min(1.0, abs(turn[3]))) > 1e-6:
            raise ValueError(
                f"{source}: expected base_link's principal axes along its link axes (a diagonal <inertia> and "
                f"<inertial><origin rpy='0 0 0'>), got them turned by the quaternion {tuple(round(q, 6) for q in turn)}"
            )
        self._configure(info)
        self.reach = self._planar_reach(start)
        p.resetBasePositionAndOrientation(
            self.body,
            (start.x, start.y, spawn_height),
            p.getQuaternionFromEuler((0.0, 0.0, start.theta)),
            physicsClientId=cid,
        )
        self.wheel_targets = (0.0, 0.0, 0.0, 0.0)
        self.odom = start.as_tuple()
        self.odom_twist = Twist2D()
        self._hub_angles = self._hub_positions()
        self.scan: LaserScan | None = None
        self.scan_hits: np.ndarray | None = None
        self.stamp = 0.0
        self._state: RobotState | None = None
        self.command(Twist2D())

    def _configure(self, info: list) -> None:
        """Passive rollers (motors off), no artificial damping, roller contacts with the ground only when touching."""
        cid, body = self._cid, self.body
        p.changeDynamics(body, -1, maxJointVelocity=JOINT_SPEED_CAP, physicsClientId=cid)
        p.setJointMotorControlArray(
            body, self.rollers, p.VELOCITY_CONTROL, forces=[0.0] * len(self.rollers), physicsClientId=cid
        )
        for j in range(-1, len(info)):
            # pybullet's default damping (0.04 (1 + |v|), quadratic) would brake the free rollers,
            # which spin at about 60 rad/s strafing at 0.5 m/s, and cost 2 % of strafing speed
            p.changeDynamics(body, j, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
            if j in self.rollers:
                p.setCollisionFilterGroupMask(body, j, ROLLER, MASKS[ROLLER], physicsClientId=cid)
                # speculative manifold points (up to the 2 cm breaking threshold) make no solver rows
                p.changeDynamics(
                    body, j, contactProcessingThreshold=0.0, lateralFriction=ROLLER_FRICTION, physicsClientId=cid
                )
            elif j in self.hubs:
                p.setCollisionFilterGroupMask(body, j, 0, 0, physicsClientId=cid)
            else:
                p.setCollisionFilterGroupMask(body, j, BODY, MASKS[BODY], physicsClientId=cid)

    def _planar_reach(self, start: Pose2D) -> float:
        """How far the body's collision shapes (all but rollers and hubs) reach from its centre in the plane (m),
        from their bounding boxes at yaw 0, which hold every shape (the base's box within 1 mm)."""
        cid, out = self._cid, 0.0
        for j in range(-1, p.getNumJoints(self.body, physicsClientId=cid)):
            if j in self.rollers or j in self.hubs:
                continue
            lo, hi = p.getAABB(self.body, j, physicsClientId=cid)
            dx = max(abs(lo[0] - start.x), abs(hi[0] - start.x))
            dy = max(abs(lo[1] - start.y), abs(hi[1] - start.y))
            out = max(out, math.hypot(dx, dy))
        return out

    def _hub_positions(self) -> list[float]:
        return [s[0] for s in p.getJointStates(self.body, self.hubs, physicsClientId=self._cid)]

    def command(self, twist: Twist2D) -> None:
        """Body twist -> IK with the wheel-speed limit (direction kept) -> hub velocity targets."""
        if not twist.is_finite():
            raise ValueError(f"{self.name}: expected a finite twist, got {twist}")
        _, wheels = self.geometry.limit(twist, self.max_wheel_speed)
        if self.actuator_noise:
            noisy = np.asarray(wheels) + self._rng_act.normal(0.0, self.actuator_noise, 4)
            wheels = tuple(np.clip(noisy, -self.wheel_cap, self.wheel_cap).tolist())
        self.wheel_targets = tuple(float(w) for w in wheels)
        try:
            p.setJointMotorControlArray(
                self.body,
                self.hubs,
                p.VELOCITY_CONTROL,
                targetVelocities=self.wheel_targets,
                forces=self.wheel_torque,
                physicsClientId=self._cid,
            )
        except Exception:  # as the window closed, pybullet fails, or returns None mid-call
            self._check_window()
            raise

    def stop(self) -> None:
        """Zero the hub targets; nothing to stop once the window, and the simulation with it, is gone."""
        if p.isConnected(physicsClientId=self._cid):
            try:
                self.command(Twist2D())
            except WindowClosed:  # closed since the check: a finished run must still be written
                pass

    def _check_window(self) -> None:
        if self._gui:
            check_window(self._cid)

    def reset_odometry(self) -> None:
        """Start odometry at the current true pose and encoder angles (after the robots settle)."""
        self.odom = self.truth()[0].as_tuple()
        self.odom_twist = Twist2D()
        self._hub_angles = self._hub_positions()

    def update_odometry(self, dt: float) -> None:
        """Encoder odometry: mean hub speeds over the step (angle deltas / dt) plus seeded noise, FK, integrated."""
        angles = self._hub_positions()
        wheels = [(a - b) / dt for a, b in zip(angles, self._hub_angles, strict=True)]
        self._hub_angles = angles
        v = encoder_twist(self.geometry, tuple(wheels), self.odometry_noise, self._rng_odo)
        self.odom = integrate_twist(*self.odom, v.vx, v.vy, v.omega, dt)
        self.odom_twist = v

    def invalidate(self, stamp: float) -> None:
        """Physics moved on: the next read() queries PyBullet again."""
        self.stamp = stamp
        self._state = None

    def truth(self) -> tuple[Pose2D, Twist2D]:
        """Ground-truth planar pose of base_link and its body-frame twist."""
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self._cid)
        lin, ang = p.getBaseVelocity(self.body, physicsClientId=self._cid)
        th = yaw_of(orn)
        c, s = math.cos(th), math.sin(th)
        return Pose2D(pos[0], pos[1], th), Twist2D(c * lin[0] + s * lin[1], -s * lin[0] + c * lin[1], ang[2])

    def read(self) -> RobotState:
        if self._state is None:
            try:
                pose, twist = self.truth()
            except Exception:
                self._check_window()
                raise
            ox, oy, oth = self.odom
            odometry = Pose2D(ox, oy, wrap_angle(oth))
            self._state = RobotState(
                self.name, self.stamp, pose, twist, self.scan, odometry, odometry_twist=self.odom_twist
            )
        return self._state

    def lidar_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Origin and rotation matrix of the lidar_link frame (the URDF frame, not the link's COM) now: without
        forward kinematics pybullet returns the frame from before the last step (v/240 behind, omega/240 turned)."""
        state = p.getLinkState(self.body, self.lidar_link, computeForwardKinematics=1, physicsClientId=self._cid)
        rot = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        return np.array(state[4]), rot
