//! The synthetic dynamic-scene generator (see docs/formats.md).
