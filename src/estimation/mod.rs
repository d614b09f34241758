//! VIO delay estimation.
