# The Motala fleet-radar agents (same ids and sensors, so examples/motala/demo/ applies) over a 7 ha field:
# tests/test_demo.py flies the demo on it. rmax0 starts far enough away that the radar wins a part.
agents:
  - id: rmax0
    platform: rotary-wing
    sensors:
      - {type: lidar, name: SICK LMS511, fov_deg: 190, range_m: 80, reference_range_m: 40, rate_hz: 25}
    cruise_speed_mps: 8
    endurance_s: 3600
    min_altitude_m: 10
    max_altitude_m: 150
    survey_altitude_m: 30
    positioning: rtk
    start: {lon: 14.9940, lat: 58.4985}
  - id: fw0
    platform: fixed-wing
    sensors:
      - {type: camera, name: Sony ActionCam, fov_deg: 70, range_m: 1000, rate_hz: 1}
    cruise_speed_mps: 12
    endurance_s: 5400
    min_altitude_m: 60
    max_altitude_m: 150
    survey_altitude_m: 80
    min_turn_radius_m: 30
    start: {lon: 15.0045, lat: 58.4998}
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
    start: {lon: 15.0020, lat: 58.4996}
