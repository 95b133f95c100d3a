# MapsServiceConfig (`skyfuse serve all --maps-config`): versions the maps service can build on a loaded 2-core box.
publish_interval_s: 15  # a version every 15 wall s (~6 in the flight); each rebuilds the whole region's terrain
final_grace_s: 10  # after done, 10 s without a chunk before missing last chunks are given up
fusion:
  voxel_m: 1.0  # one mean point per 1 m voxel and agent: ≤ ~4 per 2 m cell, the terrain's input 5–10× smaller
terrain:
  resolution_m: 2.0  # 2 m DEM cells: 800 × 600 over the 1.6 × 1.2 km region; coverage is counted per cell
  smrf:
    cell_m: 2.0  # SMRF's minimum surface on the DEM's cells (default 1 m): 4× fewer cells, half the openings, 5× faster
