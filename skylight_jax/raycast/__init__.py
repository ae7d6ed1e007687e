"""Ray casting: the BVH (host build), the watertight ray-triangle kernel, Embree -> hits."""
