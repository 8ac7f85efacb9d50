"""ABS ECU: the device under test (multiple-model adaptive slip control)."""
