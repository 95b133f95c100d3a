# fleet.yaml plus a multicopter carrying a TI IWR1443 FMCW radar flying at 10 m
# (the radar terrain paper): the same goal then splits three ways.
agents:
  - id: rmax0
    platform: rotary-wing
    sensors:
      - {type: lidar, name: SICK LMS511, fov_deg: 190, range_m: 80, reference_range_m: 40, rate_hz: 25}
    cruise_speed_mps: 6
    endurance_s: 3600
    min_altitude_m: 10
    max_altitude_m: 150
    survey_altitude_m: 48
    start: {lon: 14.9990, lat: 58.5295}
    positioning: rtk  # RTK-grade GNSS (bias ≤ 0.05 m): the map's absolute anchor
  - id: fw0
    platform: fixed-wing
    sensors:
      - {type: camera, name: Sony ActionCam, fov_deg: 70, range_m: 1000, rate_hz: 1}
    cruise_speed_mps: 12
    endurance_s: 5400
    min_altitude_m: 60
    max_altitude_m: 150
    survey_altitude_m: 100
    min_turn_radius_m: 30
    start: {lon: 15.0250, lat: 58.5395}
  - id: radar0
    platform: multicopter
    sensors:
      - {type: radar, name: TI IWR1443, fov_deg: 120, range_m: 25, rate_hz: 10}
    cruise_speed_mps: 4
    endurance_s: 1500
    min_altitude_m: 5
    max_altitude_m: 60
    survey_altitude_m: 10
    turn_time_s: 3
    start: {lon: 15.0080, lat: 58.5290}
