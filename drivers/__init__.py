"""oralscan.drivers — the bus contract, hardware descriptions and the FR3 and scanner drivers."""
