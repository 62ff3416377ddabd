# LQR against PID on the shipped default model, over the same draws: each law meets the same
# robots (net weight), the same push toward or away from the surface and the same sensor noise
# (a campaign's draws are shared by its grid points).
name: lqr_vs_pid
scenario: ../scenarios/closed_loop.yaml
seed: 23
runs: 150                # draws per law
set:
  duration: 12.0         # [s]
  setpoints: [{time: 0.0, height: 0.003}]
  buoyancy_changes: []
grid:
  controller_mode: [lqr, pid]
draws:
  sim.net_weight: {uniform: [0.29, 0.34]}               # [N]
  pushes[0].force: {uniform: [-8.0, 4.0]}               # [N]
  sim.sensor_height_noise: {choice: [5.0e-5, 1.0e-4]}   # [m]
