//! Detection (vision author fills this).
