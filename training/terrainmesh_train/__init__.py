"""PyTorch trainer of the terrainmesh refinement network (TerrainMesh paper, section V-B)."""
