//! cavepi-eval
