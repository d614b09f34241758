//! VIO in, aiding out (filled in below).
