"""What the tests and benchmarks use and the service does not: the reference planner, random
tasks and DFAs, perfect oracles. Not installed with the package."""
