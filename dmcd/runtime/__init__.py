"""The imperative shell around the core: clocks, the runner (the cycle), telemetry."""
