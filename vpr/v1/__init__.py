"""Generated gRPC stubs of package vpr.v1 (protos/generate.py)."""
