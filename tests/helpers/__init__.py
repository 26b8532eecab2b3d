"""Helpers shared by the tests and benchmarks (imported, never collected: no test_ names)."""
