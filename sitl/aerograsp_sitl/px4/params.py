"""PX4's parameter store and its MAVLink protocol (mavlink_parameters.cpp, px4-wire.md §4.2).

Values travel bytewise: an INT32 parameter's bits are copied into PARAM_VALUE.param_value's float.
PARAM_SET is taken only with the right type (INT32 = 6 for int params, REAL32 = 9 for float ones);
anything else is ignored without a reply, as are unknown names. Parameters PX4 marks
`reboot_required` store the new value at once (and echo it) but the modules keep the value they
booted with until MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

INT32 = mavlink.MAV_PARAM_TYPE_INT32
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
UINT32 = mavlink.MAV_PARAM_TYPE_UINT32
HASH_CHECK = "_HASH_CHECK"
# PX4 sends up to this many PARAM_VALUEs per mavlink loop on UDP during a list request.
LIST_BURST = 20


@dataclass
class ParamDef:
    name: str
    kind: int  # INT32 or REAL32
    default: float
    reboot_required: bool = False


# The parameters the stand-in's modules read, with PX4's defaults (v1.14+ names).
DEFINITIONS = [
    ParamDef("MAV_SYS_ID", INT32, 1, True),
    ParamDef("MAV_TYPE", INT32, 13, True),
    ParamDef("MAV_FWDEXTSP", INT32, 1),
    # 0 = MAVLink 1 until a MAVLink 2 frame arrives (PX4 <= v1.16's default), 1 = always 1,
    # 2 = always 2: PX4 main since PR #25583 (Sept 2025) uses MAVLink 1 only as an opt-in.
    ParamDef("MAV_PROTO_VER", INT32, 2, True),
    ParamDef("SYS_AUTOSTART", INT32, 4001, True),
    ParamDef("COM_OF_LOSS_T", REAL32, 1.0),
    ParamDef("COM_OBL_RC_ACT", INT32, 0),
    ParamDef("COM_FAIL_ACT_T", REAL32, 5.0),
    ParamDef("COM_DISARM_PRFLT", REAL32, 10.0),
    ParamDef("COM_DISARM_LAND", REAL32, 2.0),
    ParamDef("COM_RC_IN_MODE", INT32, 3),
    ParamDef("COM_RCL_EXCEPT", INT32, 0),
    ParamDef("EKF2_EV_CTRL", INT32, 0),
    ParamDef("EKF2_HGT_REF", INT32, 1, True),
    ParamDef("EKF2_EV_DELAY", REAL32, 0.0, True),
    ParamDef("EKF2_EV_NOISE_MD", INT32, 0),
    ParamDef("EKF2_EVP_NOISE", REAL32, 0.1),
    ParamDef("EKF2_EVV_NOISE", REAL32, 0.1),
    ParamDef("EKF2_EVA_NOISE", REAL32, 0.1),
    ParamDef("EKF2_EVP_GATE", REAL32, 5.0),
    ParamDef("EKF2_EVV_GATE", REAL32, 3.0),
    ParamDef("EKF2_EV_QMIN", INT32, 0),
    ParamDef("EKF2_NOAID_TOUT", INT32, 5000000),
    ParamDef("EKF2_RNG_CTRL", INT32, 1),
    ParamDef("EKF2_RNG_DELAY", REAL32, 5.0, True),
    ParamDef("EKF2_RNG_NOISE", REAL32, 0.05),
    ParamDef("EKF2_RNG_GATE", REAL32, 5.0),
    ParamDef("EKF2_RNG_A_HMAX", REAL32, 5.0),
    ParamDef("EKF2_RNG_A_VMAX", REAL32, 1.0),
    ParamDef("EKF2_BARO_NOISE", REAL32, 3.5),
    ParamDef("EKF2_ACC_NOISE", REAL32, 0.35),
    ParamDef("MIS_TAKEOFF_ALT", REAL32, 2.5),
    ParamDef("MPC_TKO_SPEED", REAL32, 1.5),
    ParamDef("MPC_LAND_SPEED", REAL32, 0.7),
    ParamDef("MPC_Z_VEL_MAX_UP", REAL32, 3.0),
    ParamDef("MPC_Z_VEL_MAX_DN", REAL32, 1.5),
    ParamDef("MPC_XY_VEL_MAX", REAL32, 12.0),
    ParamDef("RTL_RETURN_ALT", REAL32, 60.0),
    ParamDef("LNDMC_Z_VEL_MAX", REAL32, 0.5),
    ParamDef("LNDMC_XY_VEL_MAX", REAL32, 1.5),
    ParamDef("BAT1_N_CELLS", INT32, 4, True),
]


def float_bits(value: float, kind: int) -> float:
    """The float that carries `value` on the wire (bytewise for INT32)."""
    if kind == REAL32:
        return float(value)
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def from_wire(wire_value: float, kind: int) -> float:
    """Inverse of `float_bits`."""
    if kind == REAL32:
        return struct.unpack("<f", struct.pack("<f", wire_value))[0]
    return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])


def _name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


class ParamStore:
    """Stored values (what PARAM_VALUE reports) and active values (what modules use until reboot)."""

    def __init__(self, overrides: dict[str, float] | None = None, extra: list[ParamDef] | None = None):
        self.defs = {d.name: d for d in DEFINITIONS + list(extra or [])}
        self.order = sorted(self.defs)
        self.stored = {n: float(self.defs[n].default) for n in self.order}
        for name, value in (overrides or {}).items():
            if name not in self.defs:
                raise KeyError(f"params: unknown parameter {name!r}")
            self.stored[name] = self._coerce(name, value)
        self.active = dict(self.stored)
        self.changed: list[str] = []  # names to re-broadcast (PX4 does so after parameter_update)
        self._list_queue: list[int] = []

    def _coerce(self, name: str, value: float) -> float:
        kind = self.defs[name].kind
        return float(int(value)) if kind == INT32 else float(struct.unpack("<f", struct.pack("<f", value))[0])

    def get(self, name: str) -> float:
        return self.active[name]

    def set_local(self, name: str, value: float) -> None:
        """Set from inside (scenario, reboot-free parameters take effect at once)."""
        value = self._coerce(name, value)
        self.stored[name] = value
        if not self.defs[name].reboot_required:
            self.active[name] = value

    def reboot(self) -> None:
        self.active = dict(self.stored)
        self._list_queue = []

    def hash(self) -> int:
        crc = 0
        for name in self.order:
            d = self.defs[name]
            crc = zlib.crc32(name.encode(), crc)
            raw = struct.pack("<i", int(self.stored[name])) if d.kind == INT32 else struct.pack("<f", self.stored[name])
            crc = zlib.crc32(raw, crc)
        return crc & 0xFFFFFFFF

    def value_msg(self, mav, name: str):
        if name == HASH_CHECK:
            bits = struct.unpack("<f", struct.pack("<I", self.hash()))[0]
            # index −1 in PX4's code; the field is uint16 on the wire, so 65535
            return mav.param_value_encode(HASH_CHECK.encode(), bits, UINT32, len(self.order), 0xFFFF)
        d = self.defs[name]
        return mav.param_value_encode(name.encode(), float_bits(self.stored[name], d.kind), d.kind,
                                      len(self.order), self.order.index(name))

    def handle(self, msg, mav, sysid: int, compid: int) -> list:
        """PARAM_SET / PARAM_REQUEST_READ / PARAM_REQUEST_LIST → replies (possibly none)."""
        t = msg.get_type()
        if msg.target_system != sysid or msg.target_component not in (compid, 0):
            return []
        if t == "PARAM_REQUEST_LIST":
            self._list_queue = [-1] + list(range(len(self.order)))
            return []
        if t == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                if msg.param_index >= len(self.order):
                    return []
                return [self.value_msg(mav, self.order[msg.param_index])]
            name = _name(msg.param_id)
            if name == HASH_CHECK or name in self.defs:
                return [self.value_msg(mav, name)]
            return []
        if t == "PARAM_SET":
            name = _name(msg.param_id)
            if name == HASH_CHECK:
                self._list_queue = []  # the GCS has a matching cache: stop the bulk send
                return []
            d = self.defs.get(name)
            if d is None or msg.param_type != d.kind:
                return []  # unknown name, or wrong type: PX4 logs and sends nothing
            value = from_wire(msg.param_value, d.kind)
            if d.kind == REAL32 and not math.isfinite(value):
                return []
            self.set_local(name, value)
            return [self.value_msg(mav, name)]
        return []

    def poll_list(self, mav) -> list:
        """The next burst of a running PARAM_REQUEST_LIST."""
        out = []
        while self._list_queue and len(out) < LIST_BURST:
            i = self._list_queue.pop(0)
            out.append(self.value_msg(mav, HASH_CHECK if i < 0 else self.order[i]))
        return out
