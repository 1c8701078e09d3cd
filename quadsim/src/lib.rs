//! Quadrotor racing simulator (being written).
