"""Pipeline stages: one wrapper per kernels/*.cl file."""
