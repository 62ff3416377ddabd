# The robot's envelope under the shipped default model and LQR: how often does it touch the
# surface or escape the film, over its net weight and the size of a push toward or away from
# the surface (at 4 s, 0.1 s long), with the sensor's noise doubled for half the runs?
name: envelope
scenario: ../scenarios/closed_loop.yaml
seed: 11
runs: 100                # draws per weight
set:
  duration: 12.0         # [s]: the push at 4 s and the 1.5 N one at 8 s, then 4 s of settling
  setpoints: [{time: 0.0, height: 0.003}]
  buoyancy_changes: []
grid:
  sim.net_weight: [0.29, 0.30, 0.31, 0.32, 0.33, 0.34]   # [N]
draws:
  pushes[0].force: {uniform: [-8.0, 8.0]}                # [N], positive away from the surface
  sim.sensor_height_noise: {choice: [5.0e-5, 1.0e-4]}    # [m]
