# Parameters of the EVIE controller node (evie_controller). Load with
#   ros2 run evie_controller controller_node --ros-args --params-file config/controller.yaml
# Every value below is the default. Units in brackets; all SI. [read-only] parameters are set
# at start (or while the node is unconfigured: see Lifecycle below); the others can be changed while the node runs: each change is validated
# (the LQR is redesigned, the PID loop checked, the setpoint checked against the usable range)
# and either applied whole or refused with the reason.
#
# Lifecycle node (services /evie_controller/change_state, get_state): configure loads the
# model and designs the law (a failure is one line, in the log and in /diagnostics'
# transition_error, and the node stays unconfigured); activate starts commanding; deactivate
# sends safe_voltage once and stops commanding; cleanup releases the model. A read-only
# parameter is fixed while configured and can be set while unconfigured.
evie_controller:
  ros__parameters:
    # configure and activate at start (a standalone node); false = start unconfigured and
    # wait for the lifecycle transitions (the stack drives them) [read-only]
    autostart: true
    # lifted model YAML (evie_model.model_file format); "" = evie_model's share/models/default.yaml
    # [read-only]. A missing or malformed file fails configure with one line; with autostart
    # the node then stops with that line, exit code 1.
    model_file: ""
    # control law: lqr (LQR servo with integral action on the lifted model), pid (PID on
    # height, derivative on the estimated velocity), constant (open loop at one voltage) or
    # mpc (a QP over a horizon each step, OSQP, with the pump's and the film's limits as
    # constraints: evie_controller.mpc)
    mode: "lqr"

    # --- setpoint
    # [m] commanded gap. Refused (with the reason) outside the usable range: the model's
    # identified operating region (source.operating_region.height in the model file: the
    # heights the identification data covered; a linear model says nothing outside them)
    # intersected with [setpoint_min, setpoint_max], and only where the model's equilibrium
    # voltage for it keeps voltage_margin from both voltage limits.
    height_setpoint: 0.003
    # [m] configured lower / upper setpoint limits
    setpoint_min: 0.0005
    setpoint_max: 0.02
    # [m/s] the internal reference moves to a new setpoint at this rate. 2 mm/s keeps a
    # 0.5 -> 3.6 mm step on the stack's plant within 0.06 mm of overshoot (0.02 m/s: 1.8 mm)
    setpoint_rate: 0.002
    # [V] headroom between a setpoint's (model) equilibrium voltage and each voltage limit,
    # so the loop keeps authority to reject pushes and the linear model's equilibrium error
    # near the limits is covered: on the stack's plant the model puts 3.7 mm at 14.5 V, the
    # plant needs 15.3 V; with 1 V the highest setpoint is about 3.5 mm (14.6 V true)
    voltage_margin: 1.0

    # --- pump and its limits
    # [N/V^2] k_T in thrust = k_T V^2, used when the model file does not record it (the
    # observer reads the same keys, so both use one k_T)
    thrust_coefficient: 0.00243
    # [V] voltage saturation
    v_min: 0.0
    v_max: 15.0
    # [V/s] slew-rate limit of the command (4 V per 10 ms sample)
    slew_rate: 400.0
    # which model input a command is [read-only]: 1 = the next sample's (the observer forms
    # the estimate of a sample with the command stamped before it, and the simulator's truth
    # at a sample carries the voltage of the step that ended there), 0 = this sample's,
    # -1 = the model file's source.input_delay, else 1
    input_delay: -1

    # --- LQR weights (Bryson: 1 / largest acceptable value^2), cost per sample
    #   q_h dh^2 + q_w dw^2 + q_g dFg^2 + q_d dFd^2 + q_z z^2 + r du^2 + r_d (u_k - u_k-1)^2
    # with z the integrated height error [m s]. Chosen on the stack's plant (W_net 0.315 N,
    # 3 mm, sensor noise 0.05 mm and 2 mm/s): lower r_thrust or higher q_velocity recovers
    # faster from pushes but passes more sensor noise to the pump (see design.LqrWeights).
    lqr:
      q_height: 1.0e+08        # [1/m^2]
      q_velocity: 0.0          # [s^2/m^2]
      q_ground_force: 0.0      # [1/N^2]
      q_drag_force: 0.0        # [1/N^2]
      q_integral: 1.0e+11      # [1/(m s)^2]
      r_thrust: 2.0e+05        # [1/N^2]
      r_thrust_rate: 0.0       # [1/N^2]

    # --- PID baseline: u = u*(r) - kp (h - r) - ki z - kd w (u* the model's equilibrium
    # thrust of the reference; the closed loop on the model is checked like an LQR design)
    pid:
      kp: 200.0                # [N/m]
      ki: 800.0                # [N/(m s)]
      kd: 10.0                 # [N s/m]

    # --- MPC (mode mpc): the LQR's weights as stage cost and its Riccati solution as the
    # terminal cost; the thrust within the pump's limits and slew, and the predicted height
    # between contact_margin and height_max (soft, weighted by soft_weight). A solve that
    # fails or takes longer than time_budget is replaced by the previous plan's next move,
    # then by the LQR's answer (counted in /diagnostics: mpc_solved, mpc_shifted, mpc_lqr).
    mpc:
      horizon: 20              # [steps]
      contact_margin: 0.0005   # [m]
      height_max: 0.05         # [m] (8 mm, about the unstable equilibrium, cost IAE: docs/control.md)
      soft_weight: 1.0e+12     # [1/m^2]
      time_budget: 0.004       # [s]
      # its own weights on the height error and its integral, 10 and 100 times the LQR's
      # (the constraints make them affordable: evie_controller.mpc); the other weights are
      # lqr.*
      q_height: 1.0e+09        # [1/m^2]
      q_integral: 1.0e+13      # [1/(m s)^2]
      # the estimate's known external force (GroundEffectEstimate.external_force, when the
      # observer has an external force input) as a measured disturbance, assumed to go on
      # as disturbance_decay^k over the horizon (1 holds it)
      measured_disturbance: true
      disturbance_decay: 0.8

    # [V] voltage of mode constant; 0 = the model's equilibrium voltage of the setpoint
    constant_voltage: 0.0

    # --- watchdog
    # [s] no usable estimate (STALE status, non-finite values, or none at all) for this long
    # -> safe_voltage, counted in /diagnostics; control resumes with the next good estimate.
    # Wall time (steady clock, checked 10 times per timeout), so a stalled sim clock cannot
    # stall the watchdog. It arms with the first estimate: before it the node sends nothing.
    # In lockstep sim time stands still while the loop computes, so the stack sets 2 s there:
    # a loaded machine's pauses must not put a safe command into a deterministic run.
    estimate_timeout: 0.1
    # [s] an estimate stamped more than this after the last accepted one is dropped, so a
    # forged stamp never reaches a pump command [read-only]
    stamp_jump: 1.0
    # estimates in a row on a time line of their own (a restarted observer) that start a new
    # one [read-only]
    timeline_confirm: 5
    # [V] pump voltage while the estimate is unusable, 'auto' or a number in [0, 48]. A good
    # fallback leaves the robot with exactly one equilibrium, the stable film point, and no
    # unstable one: its thrust times the largest free-stream gain 1 + phi (1.15, the fountain
    # bump) stays below the lightest net weight, so the robot can neither escape nor stay
    # away from the surface, and three times it (the film's cushion at contact) exceeds the
    # heaviest, so it rides on the film rather than on the hull. For a robot of W_net +/- 30 %:
    # W_max / 3 < k_T V^2 < W_min / 1.15.
    # Safety limit, enforced at start and on every change: k_T V^2 < W_min / 1.15 with W_net
    # the model's (its operating point's force balance; 8.87 V for the shipped model), so
    # the pump alone can never throw the robot off its film (evie_ros_common.safety).
    # auto (the default): derived from the model's operating point and k_T, 20 % of thrust
    # below that limit, V = sqrt(0.8) V_limit (7.93 V for the shipped model): the limit
    # already allows for W_net +/- 30 %, the 20 % for the pump (a pump 25 % stronger than
    # its k_T, or a voltage 11.8 % high, stays within the limit), and the robot still rides
    # its film, which it does from 0.84 V_limit on. The node logs the value; /diagnostics
    # shows it (safe voltage [V]).
    safe_voltage: auto
    # take a safe_voltage beyond its safety limit, with a warning in the log; false refuses
    # it in one line [read-only]
    allow_unsafe_limits: false
    # --- the model check's reaction: while the observer's estimates are STATUS_MISMATCH (its
    # online model check says the model no longer fits the robot), continue (the law goes
    # on), pid (the PID of pid.* takes the pump over bumplessly: it feeds back the measured
    # height and velocity only, so a wrong model costs it no more than its feedforward) or
    # safe (safe_voltage). pid by measurement (benchmarks/bench_trust.py, docs/trust.md): over
    # 40 mismatched closed loops the median height error RMS was 0.713 mm with pid, 0.714 mm
    # with continue and 2.21 mm with safe, which left all 40 pinned to the surface; none
    # escaped
    on_model_mismatch: pid
    # [s] of estimates without MISMATCH before the law takes the pump back (bumplessly)
    mismatch_hold: 3.0
    # who may feed /evie/estimate: "" = lock onto the first publisher whose message is accepted
    # (re-locks when it leaves the graph), "*" = any, or a node name (/ns/name with a
    # namespace); other publishers' messages are counted as foreign in /diagnostics and
    # dropped undecoded [read-only]
    estimate_source: ""
