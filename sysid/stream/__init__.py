"""The stream: sources of chunks (files, the simulator), the guard that checks them, and the
per-segment statistics every estimator consumes."""
