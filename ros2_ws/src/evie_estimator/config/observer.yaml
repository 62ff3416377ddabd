# Parameters of the lifted observer node `evie_observer`
#   ros2 run evie_estimator observer_node --ros-args --params-file config/observer.yaml
#
# Topics (fixed names; remap with --ros-args -r):
#   in   /evie/state     evie_msgs/VerticalState   measured height [m] and velocity [m/s]
#   in   /evie/pump_cmd  evie_msgs/PumpCommand     pump voltage [V]; thrust u = k_T V^2 [N],
#                                                  in effect strictly after its stamp
#   in   external_force_topic (optional)           known external force [N]
#   out  /evie/estimate  evie_msgs/GroundEffectEstimate, one per model step (timer at dt),
#                        stamped with the sample time it is for
#   out  /diagnostics    diagnostic_msgs/DiagnosticArray, once a second (steady clock): status,
#                        input rates and estimate rate (per wall second), drop counts per
#                        input and reason, innovation RMS and mean NIS over the last second
#
# QoS: inputs keep-last `input_depth`, `input_reliability`; /evie/estimate reliable
# keep-last 100 (lockstep runs must not lose an estimate; also serves best-effort
# subscribers; publishing never blocks). /diagnostics reliable keep-last 10.
#
# Status of each estimate: OK; STALE when no measurement was accepted for sensor_timeout
# (prediction only, back to OK with the next good sample); DEGRADED for 1 s after a dropped
# input, while the normalised innovation exceeds innovation_threshold, or (dictionary form)
# after a measured height outside the dictionary's identified range (its observables are
# then evaluated at the range's edge; /diagnostics counts these updates as out_of_range);
# MISMATCH while the online model check is in alarm (the model no longer fits the robot).
# Every estimate carries its standard deviations (*_std): the filter's own variance combined
# with the model's error as identify measured it on held-out data (the model file's
# uncertainty; an older file without it gets its held-out RMS error, said once at start).
#
# Lifecycle node (services /evie_observer/change_state, get_state): configure loads and checks
# the model and these values (a failure is one line, in the log and in /diagnostics'
# transition_error, and the node stays unconfigured); activate starts estimating; deactivate
# stops publishing estimates; cleanup releases the model. A read-only parameter is fixed
# while configured and can be set while unconfigured (then configure again).
evie_observer:
  ros__parameters:
    # configure and activate at start (a standalone node); false = start unconfigured and
    # wait for the lifecycle transitions (the stack drives them) [read-only]
    autostart: true
    # Lifted model YAML (read-only). '' or 'default': share/evie_model/models/default.yaml.
    model_file: ""
    # lifted (default): the identified lifted model. ekf: an EKF on the simulator's default
    # physics (knows phi(h) and the drag law), the upper-bound baseline (read-only).
    estimator: lifted
    # estimator ekf only: also estimate an unknown extra force (random walk), for runs where
    # the push is not known (read-only).
    ekf_disturbance: false
    # estimator ekf only: the plant's parameters, a PlantParams YAML (flat, or the
    # simulator's own params file); '' = the simulator's defaults (read-only).
    ekf_plant_file: ""
    # [s] Timer period; 0 = the model's dt. Anything else must equal the model's dt, or the
    # node refuses to start (read-only).
    period: 0.0
    # Form: model (as the file says), dictionary (a dictionary-lifted model file, kind:
    # dictionary; the observables g(h, w, thrust) are computed from the measured height and
    # velocity), or feedthrough (exact, X+ = Al X + (CB - Al D) u + D u+) or paper (D = 0:
    # X+ = Al X + CB u) of the lifted N4SID model: the file's, or the one a dictionary file
    # carries along. A form the file does not hold stops the node with one line.
    form: model
    # Observer gain: kalman (steady-state Kalman from the model's identified noise plus the
    # sensor noise below; the only one of the dictionary form) or poles (Luenberger,
    # eigenvalues `poles`).
    gain: kalman
    # Discrete-time observer poles for gain 'poles': 4 real values, |p| < 1 (each at most
    # twice). Unstable poles are refused with the eigenvalues in the message.
    poles: [0.6, 0.6, 0.7, 0.7]
    # [m] Height sensor noise (docs/design.md: 0.05 mm accuracy).
    height_sigma: 5.0e-5
    # [m/s] Velocity noise: the least-squares slope of 20 gap readings at 1 kHz
    # (docs/conventions.md and evie_sim_node.sensors.slope_noise: 1.939 mm/s).
    velocity_sigma: 1.939e-3
    # Lifted process-noise variances [m^2, m^2/s^2, N^2, N^2] for the Kalman gain;
    # all zeros = the model's identified C Q C^T (the dictionary form always uses its Q).
    process_noise: [0.0, 0.0, 0.0, 0.0]
    # [s] No accepted measurement for this long: predict only, status STALE.
    sensor_timeout: 0.1
    # [s] wall time [read-only]. A sample is estimated as soon as its inputs are in: the
    # command answering the previous sample, and with external_force_topic the force
    # stamped with this sample (docs/conventions.md). A late input is waited for this long,
    # then the sample is filtered with the inputs at hand (counted as late_inputs). The
    # stack sets 1 s in lockstep, where inputs always come and waiting costs nothing.
    input_timeout: 0.02
    # [s] A measurement or input stamped more than this ahead of the newest accepted
    # measurement is dropped (future_stamp): one forged stamp cannot blind the observer.
    stamp_jump: 1.0
    # Measurements in a row on a time line of their own (all older than the newest accepted
    # one, or all far newer) restart the filter on that line: a restarted source.
    timeline_confirm: 5
    # Physically possible range; measurements outside it (and NaN/inf, and stamps not newer
    # than the last accepted) are dropped and counted.
    height_min: -0.005     # [m] (contact compresses a little below 0)
    height_max: 0.2        # [m]
    velocity_min: -2.0     # [m/s]
    velocity_max: 2.0      # [m/s]
    # [V] Pump commands with |V| above this are dropped and counted.
    voltage_limit: 48.0
    # Normalised innovation squared (chi^2, 2 dof) above which the status is DEGRADED;
    # 13.8 is exceeded with probability 1e-3 when the model is right. Safety limit 100 (a
    # 10-sigma innovation of one measured channel: above it DEGRADED never flags a model
    # mismatch) unless allow_unsafe_limits.
    innovation_threshold: 25.0
    # take an innovation_threshold beyond its safety limit, with a warning in the log; false
    # refuses it in one line [read-only]
    allow_unsafe_limits: false
    # --- The online model check (evie_estimator.observers.model_check): the scatter of the
    # normalised innovations about their own trend over a sliding window, against its null
    # distribution measured by identify on held-out data. An alarm makes the estimates
    # MISMATCH and counts in /diagnostics (model_check_alarms, model_check_flagged).
    model_check:
      # [1/h] false alarms per hour of running like identify's held-out data (its
      # excitation: a push every few seconds, into contact), with a model that fits; the
      # threshold follows from it; 0 switches the check off. 10 by measurement
      # (benchmarks/bench_trust.py, docs/trust.md): on the shipped model no alarm in 60
      # nominal closed loops of 30 s with four pushes each, and every run whose Fg or Fd
      # estimate fell below 50 % fit detected; at 1 a third of those were missed
      false_alarm_rate: 10.0
      # [s] the window: about as long as the robot's transient after a push
      window: 1.0
      # [s] no alarm this long after the filter starts or restarts (its own start-up)
      warmup: 4.0
      # auto | judge | skip: skip leaves unjudged the samples whose pump voltage lies
      # outside the voltages the model was identified on (source.operating_region in its
      # file, +-0.25 V); a whole window of them alarms out_of_region. auto: skip for a model
      # identified on less than a closed loop's 9 to 15 V, judge for the others. By
      # measurement (docs/trust.md): a model identified on 10-14 V mispredicts where the
      # controller drives the pump below that, after a push away, although it fits, and
      # skip removed all of its 18 false alarms in 60 nominal runs (it then detected 18 of
      # its 27 spoiled runs; judge, 21 or 22); the shipped model (8.5-15.5 V) shows its
      # misfits there, and skip would have missed 4 more of its 25 spoiled runs
      outside_voltage: auto
    # --- the measurement gate (evie_estimator.observers.measurement_gate), counted in
    # /diagnostics: spikes_rejected, heights_kept, changes_confirmed, gate_forced,
    # stuck_rejected, no_echo. Each measurement's innovation is measured per channel against
    # the sensor sigmas above and a recent scale: q = (nu_h / (height_sigma s_h))^2 +
    # (nu_w / (velocity_sigma s_w))^2 (chi^2, 2 dof; s_h the median height innovation of the
    # last gate_scale_window kept ones over 0.6745, at least 1; s_w follows it up to
    # gate_push_scale only, since the velocity carries every spike of its 20 readings). A
    # measurement with q above spike_gate is a suspect: filtered on its height alone when
    # that passes (the velocity replaced by its prediction), else predicted, and judged by
    # the next height. Had it been real (a push, a buoyancy change, a bias step move the
    # velocity and the following readings the same way) the next height would have moved
    # with it; if it did (log-likelihood ratio above 2) it is filtered whole, one sample late
    # (changes_confirmed), and the change is followed while it goes on; else it was a spike.
    # 0 = no spike gate.
    spike_gate: 25.0
    # kept measurements whose median height innovation sets the height's recent scale
    gate_scale_window: 10
    # suspect spikes in a row after which a measurement is filtered anyway (the gate never
    # blinds the observer for long)
    gate_max_rejections: 5
    # [N] a change of the known external force by more than this opens a push window: the
    # model fits worst then (velocity innovations of 10 sigma as the shipped closed loop's
    # 5 N push presses the robot into the surface), so both scales are at least
    # gate_push_scale until gate_push_hold after the last such change
    gate_push_change: 0.2
    # [s] how long a push window stays open after the last change of the known force
    gate_push_hold: 0.3
    # least scale of each channel in a push window: the contact's innovations need about 3
    # (q 26 at 3 on one seed of eight), spikes there pass as it grows
    gate_push_scale: 3.5
    # heights in a row within stuck_tolerance that make a stuck sensor (or one capped at its
    # maximum range): predicted until a height differs; STALE once every measurement has
    # been refused for sensor_timeout. 0 = off, else >= 2. A height of +inf (no echo,
    # REP 117) is a missing sample: predicted, counted as no_echo, not a dropped input.
    stuck_samples: 3
    # [m] largest difference of two heights that counts as the same reading (0: bit-
    # identical; Gaussian noise of sigma gives two readings within d with probability about
    # d / (sigma sqrt(pi)): 1 % for 0.9 um at 0.05 mm)
    stuck_tolerance: 0.0
    # [N/V^2] Pump k_T, used only when the model file's `source` does not record it.
    thrust_coefficient: 2.43e-3
    # Known external force input (read-only); '' = none, so an unknown push shows up as
    # model mismatch. In simulation: evie/truth (field external_force; relative, so that it
    # is the robot's own under a namespace); on a rig a load cell.
    external_force_topic: ""
    # evie_msgs/msg/SimTruth (external_force) or geometry_msgs/msg/WrenchStamped (force.z).
    external_force_type: evie_msgs/msg/SimTruth
    # Input QoS (read-only): reliable (lossless; needs reliable publishers, as the stack's
    # nodes are) or best_effort (also matches best-effort sensor drivers).
    input_reliability: reliable
    # Keep-last depth of the input subscriptions [messages] [read-only]: deep enough that a
    # burst of 10,000 bad messages in a second is taken and counted whole (a queue of 100
    # lost 1,500 to 2,200 of them, silently: a subscriber sees no event when its keep-last
    # queue overflows, measured with Fast DDS 2.14), and a descheduled observer loses no
    # sample at 1 kHz.
    input_depth: 1000
    # who may feed /evie/state: "" = lock onto the first publisher whose message is accepted
    # (re-locks when it leaves the graph), "*" = any, or a node name (/ns/name with a
    # namespace); other publishers' messages are counted as foreign in /diagnostics and
    # dropped undecoded [read-only]
    state_source: ""
    # who may feed /evie/pump_cmd: "" = lock onto the first publisher whose message is accepted
    # (re-locks when it leaves the graph), "*" = any, or a node name (/ns/name with a
    # namespace); other publishers' messages are counted as foreign in /diagnostics and
    # dropped undecoded [read-only]
    pump_cmd_source: ""
    # who may feed the external force topic: "" = lock onto the first publisher whose message is accepted
    # (re-locks when it leaves the graph), "*" = any, or a node name (/ns/name with a
    # namespace); other publishers' messages are counted as foreign in /diagnostics and
    # dropped undecoded [read-only]
    external_force_source: ""
