//! cavepi-perception (being written).
