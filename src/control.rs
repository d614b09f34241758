//! (daemon author fills this)
