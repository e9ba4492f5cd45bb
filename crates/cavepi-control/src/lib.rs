//! cavepi-control
