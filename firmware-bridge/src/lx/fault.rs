//! The LED fault bitmask of LED_ERROR_WRITE/READ (\[LXPDF\] Table 3): which faults make the LED
//! flash. It configures the alarm; it is not a live fault register.

/// Bit set of servo faults: 1 over-temperature, 2 over-voltage, 4 locked rotor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct FaultMask(u8);

impl FaultMask {
    pub const NONE: FaultMask = FaultMask(0);
    pub const OVER_TEMPERATURE: FaultMask = FaultMask(1);
    pub const OVER_VOLTAGE: FaultMask = FaultMask(2);
    pub const LOCKED_ROTOR: FaultMask = FaultMask(4);
    pub const ALL: FaultMask = FaultMask(7);

    /// Keeps every bit, so a value outside 0..=7 can be reported rather than lost.
    pub fn from_bits(bits: u8) -> FaultMask {
        FaultMask(bits)
    }

    pub fn bits(self) -> u8 {
        self.0
    }

    pub fn contains(self, other: FaultMask) -> bool {
        self.0 & other.0 == other.0
    }

    pub fn union(self, other: FaultMask) -> FaultMask {
        FaultMask(self.0 | other.0)
    }
}
