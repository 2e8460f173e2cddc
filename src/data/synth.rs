//! Reader for our synthetic benchmark format (written by `pointst3r synth`; see docs/formats.md).
