# Identification run: open-loop pump excitation over the usable voltage range, with pushes
# toward and away from the surface, so that N4SID sees the whole operating region.
# Regenerate the shipped default model with:
#   ros2 run evie_bringup stack excitation.yaml -o out && \
#   ros2 run evie_estimator identify out/excitation.mcap -o ros2_ws/src/evie_model/models/default.yaml
name: excitation
# 360 s, not 180: the dictionary model learns from the longer run (bench_observer_forms.py:
# closed-loop Fd 82.7 -> 86.5 % with sensor noise, 87.3 -> 90.7 % with true h, w), while a
# wider voltage range (5 or 0 to 15 V) pins the robot to the surface and costs 33 to 41 points
duration: 360.0          # [s] sim time
mode: lockstep           # deterministic, as fast as the loop allows
rate_hz: 100.0           # [Hz] sample rate = the model's dt of 0.01 s
process: single
seed: 1                  # sensor noise seed
controller_mode: excitation
excitation:
  voltage: [9.0, 15.0]   # [V] step levels drawn uniformly
  hold: [0.4, 2.5]       # [s] how long each level is held
  dither: 0.15           # [V] white dither on top, every sample
  seed: 5
sim:
  net_weight: 0.315      # [N] beta = W_net / T(12 V) = 0.9
  initial_height: 0.0027 # [m] the film's stable point at 12 V
# pushes [N, positive away from the surface], alternating direction: 1 to 5 N for 50 to 100 ms
# toward the surface, 1 to 3.5 N for 15 to 25 ms away from it (longer pushes away make the
# open-loop robot escape past the unstable equilibrium, and data in free stream teach the
# model nothing about the film)
pushes:
  - {time: 3.00, force: -2.81, duration: 0.078}
  - {time: 7.85, force: 2.16, duration: 0.02}
  - {time: 12.02, force: -1.74, duration: 0.076}
  - {time: 16.28, force: 2.98, duration: 0.016}
  - {time: 19.89, force: -1.36, duration: 0.09}
  - {time: 24.28, force: 1.1, duration: 0.025}
  - {time: 29.21, force: -3.62, duration: 0.081}
  - {time: 32.52, force: 1.04, duration: 0.02}
  - {time: 35.64, force: -1.76, duration: 0.062}
  - {time: 38.70, force: 2.16, duration: 0.019}
  - {time: 43.38, force: -3.08, duration: 0.082}
  - {time: 47.38, force: 2.66, duration: 0.02}
  - {time: 50.94, force: -4.99, duration: 0.1}
  - {time: 55.62, force: 2.77, duration: 0.018}
  - {time: 59.08, force: -2.16, duration: 0.054}
  - {time: 63.61, force: 2.0, duration: 0.023}
  - {time: 67.38, force: -4.83, duration: 0.092}
  - {time: 70.38, force: 1.52, duration: 0.024}
  - {time: 74.32, force: -4.92, duration: 0.07}
  - {time: 77.47, force: 2.57, duration: 0.023}
  - {time: 81.01, force: -1.35, duration: 0.067}
  - {time: 85.94, force: 2.9, duration: 0.016}
  - {time: 89.43, force: -1.4, duration: 0.053}
  - {time: 94.02, force: 1.44, duration: 0.021}
  - {time: 97.91, force: -1.76, duration: 0.087}
  - {time: 101.17, force: 2.61, duration: 0.016}
  - {time: 105.01, force: -1.85, duration: 0.063}
  - {time: 109.95, force: 3.01, duration: 0.018}
  - {time: 114.72, force: -1.84, duration: 0.07}
  - {time: 119.43, force: 2.6, duration: 0.016}
  - {time: 124.41, force: -1.85, duration: 0.063}
  - {time: 128.96, force: 1.82, duration: 0.018}
  - {time: 132.11, force: -1.36, duration: 0.079}
  - {time: 135.60, force: 2.5, duration: 0.019}
  - {time: 139.51, force: -4.84, duration: 0.074}
  - {time: 143.66, force: 3.17, duration: 0.017}
  - {time: 146.97, force: -4.63, duration: 0.091}
  - {time: 150.47, force: 1.47, duration: 0.022}
  - {time: 155.35, force: -1.79, duration: 0.098}
  - {time: 160.11, force: 2.51, duration: 0.019}
  - {time: 163.32, force: -1.15, duration: 0.098}
  - {time: 166.80, force: 2.76, duration: 0.018}
  - {time: 171.45, force: -3.39, duration: 0.065}
  - {time: 174.80, force: 2.8, duration: 0.016}
  # 180 to 360 s: alternating_pushes(180, numpy.random.default_rng(6), every=4.0) + 180 s
  - {time: 181.00, force: -2.37, duration: 0.077}
  - {time: 184.48, force: 3.47, duration: 0.019}
  - {time: 189.01, force: -2.32, duration: 0.084}
  - {time: 193.73, force: 1.13, duration: 0.016}
  - {time: 199.13, force: -4.92, duration: 0.05}
  - {time: 204.44, force: 1.12, duration: 0.023}
  - {time: 207.27, force: -2.73, duration: 0.092}
  - {time: 211.78, force: 1.47, duration: 0.016}
  - {time: 215.76, force: -3.16, duration: 0.088}
  - {time: 218.19, force: 1.35, duration: 0.024}
  - {time: 221.95, force: -2.28, duration: 0.079}
  - {time: 225.62, force: 2.14, duration: 0.024}
  - {time: 229.78, force: -2.1, duration: 0.099}
  - {time: 235.36, force: 1.78, duration: 0.019}
  - {time: 240.88, force: -4.47, duration: 0.053}
  - {time: 246.20, force: 1.15, duration: 0.024}
  - {time: 249.15, force: -2.75, duration: 0.089}
  - {time: 251.17, force: 3.0, duration: 0.022}
  - {time: 257.07, force: -2.01, duration: 0.058}
  - {time: 262.43, force: 1.69, duration: 0.016}
  - {time: 266.24, force: -3.17, duration: 0.071}
  - {time: 271.71, force: 2.64, duration: 0.021}
  - {time: 276.08, force: -2.8, duration: 0.061}
  - {time: 282.03, force: 2.92, duration: 0.024}
  - {time: 286.17, force: -3.52, duration: 0.093}
  - {time: 289.76, force: 1.5, duration: 0.02}
  - {time: 294.05, force: -4.13, duration: 0.066}
  - {time: 299.36, force: 3.09, duration: 0.025}
  - {time: 301.60, force: -4.23, duration: 0.086}
  - {time: 307.08, force: 2.19, duration: 0.02}
  - {time: 311.21, force: -4.83, duration: 0.058}
  - {time: 317.16, force: 3.39, duration: 0.018}
  - {time: 319.99, force: -3.93, duration: 0.054}
  - {time: 325.25, force: 3.38, duration: 0.017}
  - {time: 328.85, force: -2.2, duration: 0.059}
  - {time: 331.30, force: 1.71, duration: 0.023}
  - {time: 336.08, force: -1.5, duration: 0.073}
  - {time: 340.43, force: 1.46, duration: 0.025}
  - {time: 346.28, force: -3.31, duration: 0.056}
  - {time: 348.97, force: 2.37, duration: 0.025}
  - {time: 354.46, force: -2.79, duration: 0.085}
  - {time: 357.50, force: 3.21, duration: 0.024}
