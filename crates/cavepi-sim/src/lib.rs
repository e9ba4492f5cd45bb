//! cavepi-sim
