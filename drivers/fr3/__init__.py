"""oralscan.drivers.fr3 — Franka Research 3 description, limits, 1 kHz streamer and driver."""
