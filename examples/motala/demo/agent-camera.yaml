# AgentConfig for fw0 (`skyfuse agent -c`): the photogrammetric camera at 100 m, decimated.
sensor: camera
sensor_config:
  # One point per 32 × 32 pixels: 1.07 m apart at 100 m (GSD 3.3 cm), ~3.5 per 2 m DEM cell;
  # ~1500 points per vehicle second, 1.8 M for the leaf (16 px gave 7 M).
  pixels_per_point: 32
  # An exposure every 3 s: 36 m baseline at 12 m/s, so the stereo depth noise is 0.05 m instead of 0.14 m
  # (σ = 0.5 px · r² / (B · f)), and a third of the rays are cast (each ground point is kept from one exposure).
  image_interval_s: 3
  # No exposure while the fixed-wing banks more than 10° (ArduPilot's CAM_MAX_ROLL): its turns gave whole images
  # metres off through the fast-changing attitude, and they fall outside its part anyway.
  max_tilt_deg: 10
# 12 vehicle s per chunk: four exposures (a chunk shorter than the interval could hold none).
chunk_s: 12
