"""The library (vpr/): models, forward engines, re-ranking, gallery, inputs, geo, synthetic data, CLI, ingest, layering."""
