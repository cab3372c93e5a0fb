"""Files: session CSV + sidecar, the calibration document, atomic writes."""
