"""Geometry: meshes, adjacency and edge lengths, ray casting, coordinate frames."""
