"""The residual codec: per-link cylindrical residual grids, the shared model, frame encoding and rebuild."""
