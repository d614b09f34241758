"""The arm's serial devices in the simulator: the LX-15D servo bus and the GY-53, each on a pty,
driving and reading the MuJoCo arm.

Owns the glue between the device emulators (``servo_bus``, ``gy53_emu``, sans-IO cores on their own
pty threads) and ``World``: once per lockstep step (250 Hz) ``step(t_s)`` hands the servos the
measured joints, advances their setpoints and the slider's motor-mode integration to ``t_s``, and
gives the world the joint targets when they changed. The servos start at the units of
``world.STOW`` and unloaded, so the vehicle boots with the arm stowed and the battery at 0 until
the daemon commands them. Motions start on the simulation's clock (the last ``step`` time), so a
simulation slower than real time moves the arm at simulated speed; the pty threads answer on the
wall clock, as the devices would.

Cost per step: one ``arm_joint_positions()``, a few float operations under the bus lock, and a
``set_arm_targets`` only while something moves (about 40 µs; the loop has 4 ms).

The scenario's ``[arm]`` table (``ARM_SCHEMA``; all optional): ``enabled`` (true), ``echo`` (true:
the single-wire UART echo), ``reply_latency_ms`` (1.0), ``slider_max_speed_mps`` (0.15),
``servo_max_speed_dps`` (375), ``gy53_garbage_prob`` (0), ``gy53_mode`` (2),
``silent_servos`` ([]: ids that stop answering, for fault tests).
"""

from __future__ import annotations

import math
from pathlib import Path

from .gy53_emu import MODES as GY53_MODES
from .gy53_emu import Gy53, PtyGy53
from .servo_bus import ArmServos, JointMap, PtyServoBus

# key -> (type, default): scenario.py validates the types with it, check_config the values
ARM_SCHEMA = {
    "enabled": (bool, True),
    "echo": (bool, True),
    "reply_latency_ms": (float, 1.0),
    "slider_max_speed_mps": (float, 0.15),
    "servo_max_speed_dps": (float, 375.0),
    "gy53_garbage_prob": (float, 0.0),
    "gy53_mode": (int, 2),
    "silent_servos": (list, []),
}


def check_config(cfg: dict | None) -> dict:
    """The ``[arm]`` table with its defaults filled in; ValueError naming the key otherwise."""
    raw = dict(cfg or {})
    unknown = sorted(k for k in raw if k not in ARM_SCHEMA)
    if unknown:
        raise ValueError(f"unknown key 'arm.{unknown[0]}' (known: {', '.join(ARM_SCHEMA)})")
    out = {}
    for key, (typ, default) in ARM_SCHEMA.items():
        v = raw.get(key, default)
        if typ is bool:
            if not isinstance(v, bool):
                raise ValueError(f"key 'arm.{key}' must be true or false, got {v!r}")
        elif typ is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"key 'arm.{key}' must be a finite number, got {v!r}")
            v = float(v)
        elif typ is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"key 'arm.{key}' must be an integer, got {v!r}")
        elif not isinstance(v, typ):
            raise ValueError(f"key 'arm.{key}' must be a {typ.__name__}, got {v!r}")
        out[key] = list(v) if typ is list else v
    if not 0.0 <= out["reply_latency_ms"] <= 1000.0:
        raise ValueError(f"key 'arm.reply_latency_ms' must be in [0, 1000], got {out['reply_latency_ms']}")
    if not 0.0 < out["slider_max_speed_mps"] <= 10.0:
        raise ValueError(f"key 'arm.slider_max_speed_mps' must be in (0, 10], got {out['slider_max_speed_mps']}")
    if not 0.0 < out["servo_max_speed_dps"] <= 100000.0:
        raise ValueError(f"key 'arm.servo_max_speed_dps' must be > 0, got {out['servo_max_speed_dps']}")
    if not 0.0 <= out["gy53_garbage_prob"] <= 1.0:
        raise ValueError(f"key 'arm.gy53_garbage_prob' must be in [0, 1], got {out['gy53_garbage_prob']}")
    if out["gy53_mode"] not in GY53_MODES:
        raise ValueError(f"key 'arm.gy53_mode' must be 0, 1, 2 or 3, got {out['gy53_mode']}")
    for i, sid in enumerate(out["silent_servos"]):
        if isinstance(sid, bool) or not isinstance(sid, int) or not 0 <= sid <= 253:
            raise ValueError(f"key 'arm.silent_servos[{i}]' must be a servo id 0..253, got {sid!r}")
    return out


class ArmDevices:
    """The servo bus (servos 1–5) and the GY-53 of one simulated vehicle, on two ptys."""

    def __init__(self, world, cfg: dict | None, seed: int, link_dir=None, joint_map: JointMap | None = None):
        from . import world as world_mod  # the arm's constants; the physics is the caller's

        self.cfg = check_config(cfg)
        c = self.cfg
        self.world = world
        jm = joint_map or JointMap(slider_max_speed_mps=c["slider_max_speed_mps"])
        self.servos = ArmServos(jm, stow=world_mod.STOW, slider_range_m=world_mod.SLIDER_RANGE_M,
                                gripper_max_half_gap_m=world_mod.GRIPPER_MAX_HALF_GAP_M,
                                servo_max_speed_dps=c["servo_max_speed_dps"], silent_ids=c["silent_servos"],
                                reply_latency_ms=c["reply_latency_ms"])
        self._t_s = float(getattr(world, "time_s", 0.0))
        # commands take effect on the simulation's clock, at the step they arrive in
        self.servos.bus.motion_clock = lambda: self._t_s
        link_dir = Path(link_dir) if link_dir is not None else None
        self.gy53 = Gy53(seed=int(seed) + 53, mode=c["gy53_mode"], garbage_prob=c["gy53_garbage_prob"],
                         slider_m=world_mod.STOW[4])
        self.servo_pty = PtyServoBus(self.servos.bus, link_path=link_dir / "servo_bus" if link_dir else None,
                                     echo=c["echo"], reply_latency_ms=c["reply_latency_ms"])
        try:
            self.gy53_pty = PtyGy53(self.gy53, link_path=link_dir / "gy53" if link_dir else None)
        except BaseException:
            self.servo_pty.close()
            raise
        self.steps = 0

    def step(self, t_s: float) -> None:
        measured = self.world.arm_joint_positions()
        self._t_s = t_s
        targets = self.servos.step(t_s, measured)
        if targets is not None:
            self.world.set_arm_targets(*targets)
        self.gy53.slider_m = measured["slider"]
        self.steps += 1

    def ptys(self) -> dict:
        return {"servo_bus": self.servo_pty.path, "gy53": self.gy53_pty.path}

    def stats(self) -> dict:
        return {"servo_bus": self.servo_pty.stats, "gy53": self.gy53_pty.stats}

    def close(self) -> None:
        self.servo_pty.close()
        self.gy53_pty.close()
