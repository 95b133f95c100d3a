# SitlConfig for fw0's vehicle (`skyfuse sitl -c`): plain GNSS: a known bias of 2.5 m (north 2.0, east -1.5, down 0.3), which registration must find.
errors:
  gnss_bias_m: [2.0, -1.5, 0.3]  # north, east, down (m)
  # RTK-grade noise on top of the bias, as tests/test_deployment.py's vehicles: centimetres of noise and wander,
  # so what registration must remove is the constant bias alone.
  gnss_noise_m: 0.02
  gnss_noise_vertical_m: 0.03
  gnss_walk_m: 0.01
  attitude_noise_rad: 0.0005
  position_noise_m: 0.01
# The vehicle's own cost per simulated second (pure Python), which --speedup multiplies: 3 vehicles at 25× on 2 cores.
physics_rate_hz: 20  # kinematics at 20 Hz: 10 Hz ran 15-20x but covered only 95 % (50 Hz: 99.98 %, but 5-9x)
telemetry_rate_hz: 10  # pose and SIM_STATE at the default 10 Hz: a pose every 0.6-1.2 m
raw_sensors: false  # no HIGHRES_IMU / GPS_RAW_INT: the agents georeference with the autopilot's estimate
