"""Ground operations: hazard maps, geodesics, sun and shadows, keep-out paths, driving."""
