//! Missions (daemon author fills this).
