//! TAP-Vid 2D/3D and PIPs++ metrics, identical to the reference implementations.
