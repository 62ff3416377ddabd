# Closed loop on the identified default model: hold a stand-off height through pushes, a
# setpoint step and a buoyancy change. This is the run `make demo` reports on.
name: closed_loop
duration: 30.0           # [s] sim time
mode: lockstep
rate_hz: 100.0           # [Hz] = 1 / model dt
process: single
seed: 2
model_file: default      # the shipped model, evie_model's models/default.yaml
controller_mode: lqr
sim:
  net_weight: 0.315      # [N] as in the excitation run the model was identified on
  initial_height: 0.003  # [m]
observer:
  # The paper fed its observer the applied push; in simulation it comes from /evie/truth
  # (relative: the robot's own truth, under the stack's namespace when it has one).
  external_force_topic: evie/truth
setpoints:               # [s, m]
  - {time: 0.0, height: 0.003}
  - {time: 12.0, height: 0.0025}
  - {time: 20.0, height: 0.003}
pushes:                  # [N, positive away from the surface], [s]
  - {time: 4.0, force: -5.0, duration: 0.1}
  - {time: 8.0, force: 1.5, duration: 0.05}
buoyancy_changes:        # [N] net weight change from then on (positive: heavier)
  - {time: 24.0, delta: 0.06}
