"""oralscan.calibration — hand-eye calibration (AX = XB) refined by ICP against the phantom."""
