"""The synthetic world itself: roads and junctions, traffic behaviour, the simulation, the map raster."""
