"""oralscan.drivers.scanner — scanner driver and its pluggable depth sources."""
