# AgentConfig for rmax0 (`skyfuse agent -c`): the SICK LMS511 decimated to what the services keep up with.
sensor: lidar
sensor_config:
  # The data sheet's slowest mirror (25 Hz): at 6 m/s the scan lines are 0.24 m apart, denser than any 2 m DEM cell needs.
  scan_rate_hz: 25
  # 1° between beams: 0.8 m apart at nadir from 48 m, ~1.7 m at 45°, a dense enough target for registering the camera:
  # ~2100 points per vehicle second, 2.4 M for the leaf (0.5° gave 9.7 M, which the maps service took minutes over).
  angular_resolution_deg: 1.0
# 10 vehicle s per chunk: 0.4 wall s at --speedup 25, ~120 chunks for the leaf, each ~15 k points.
chunk_s: 10
