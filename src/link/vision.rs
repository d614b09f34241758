//! (link author fills this)
