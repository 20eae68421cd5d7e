import drifteval  # noqa: F401  (configures float64 and the compilation cache before any test)
