//! End-to-end tests of the fare server live in `tests/` of this package (issue 6).
