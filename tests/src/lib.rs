//! End-to-end test support for hopbench (the tests live in `tests/e2e`).
