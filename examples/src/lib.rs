//! Glue between quadsim and rl, shared by the example binaries (being written).
