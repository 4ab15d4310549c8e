"""The Zarr v3 campaign store."""
