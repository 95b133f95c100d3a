# AgentConfig for radar0 (`skyfuse agent -c`): the TI IWR1443 at 10 m.
sensor: radar
# The on-chip mode (the default; raw ADC simulation costs ~100× more): ≤ 100 detections a frame at 10 Hz,
# ~190 points per vehicle second after the radar paper's post-filter, 0.2 M for the leaf.
sensor_config: {mode: onchip}
# 10 vehicle s per chunk: 100 frames, 0.4 wall s at --speedup 25.
chunk_s: 10
