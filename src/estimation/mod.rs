//! VIO delay estimation (link author fills this).
