from test_fw_cli import drive_and_watch

def test_dbg():
    poses, traffic = drive_and_watch(["--pattern", "wheels", "--speed", "0.2"])
    vel = [(d.signals) for d in traffic if d.name == "WHEEL_VEL"]
    turning = []
    for s in vel:
        fast = [w for w in ("FL", "FR", "RL", "RR") if s[f"Vel{w}"] > 3.0]
        if fast and (not turning or turning[-1] != fast[0]):
            turning.append(fast[0])
    names = {}
    for d in traffic:
        names[d.name] = names.get(d.name, 0) + 1
    st = [d.signals for d in traffic if d.name == "STATUS"]
    import json, pathlib; pathlib.Path("/tmp/dbg.json").write_text(json.dumps([names, st, vel, [repr(d) for d in traffic if d.name in ("ERROR","CONTROL","WHEEL_CMD")]], default=str))
    assert turning == ["FL", "FR", "RL", "RR"], (names, st[::50], vel[::50], [d for d in traffic if d.name in ("ERROR","CONTROL")])
