"""Plain, slow implementations the tests and benchmarks hold the service's fast ones to."""
