"""The scene: terrain, pit and crater meshes, DEMs -> Scene."""
