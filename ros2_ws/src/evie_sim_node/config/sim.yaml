# Parameters of the EVIE simulator node (evie_sim). Load with
#   ros2 run evie_sim_node sim_node --ros-args --params-file config/sim.yaml
# Every value below is the default. Units in brackets; all SI. Read-only parameters (set at
# start only) are marked [read-only]; the others can be changed while the node runs (the
# plant is swapped whole between two steps, after validation).
# PlantParams.from_yaml() reads the plant part of this file too.
evie_sim:
  ros__parameters:
    # --- node: stepping, start, pump command handling, sensor, pushes
    # realtime (wall-clock timer at rate_hz) or lockstep (one step per pump command, deterministic) [read-only]
    mode: "realtime"
    # [Hz] simulation output rate (truth, state, /clock) [read-only]
    rate_hz: 200.0
    # [s] largest RK4 step; each output step uses ceil(1/(rate_hz max_step)) sub-steps
    max_step: 0.001
    # [m] initial gap; negative = the film's stable equilibrium at initial_voltage [read-only]
    initial_height: -1.0
    # [m/s] initial dh/dt [read-only]
    initial_velocity: 0.0
    # [V] pump voltage before the first command
    initial_voltage: 12.0
    # seed of the sensor noise generator [read-only]
    seed: 0
    # [s] sim time without a pump command before pump_timeout_voltage applies; 0 = never
    pump_timeout: 0.5
    # [V] fallback voltage after pump_timeout: the pump driver's own safe voltage, 'auto' or
    # a number in [0, 1000]. 12 V would throw the robot off the surface at the first push
    # away from it once the controller is gone.
    # Safety limit, enforced at start and on every change: at most the voltage whose thrust
    # times the plant's largest 1 + phi(h) beyond the film stays below W_net - 30 % (8.92 V
    # for W_net 0.315 N, 11.90 V for this file's 0.56 N; evie_ros_common.safety), unless
    # allow_unsafe_limits.
    # auto (the default): derived from the plant as it is now (net_weight, roughness, ...),
    # 20 % of thrust below that limit, V = sqrt(0.8) V_limit (7.98 V for 0.315 N, 10.64 V
    # for 0.56 N): the limit already allows for W_net +/- 30 %, the 20 % for the pump
    # (a pump 25 % stronger than k_T says, or a voltage 11.8 % high, stays within the limit),
    # and with docs/design.md's ground force the robot still rides its film, which it does
    # from 0.84 V_limit on. The node logs the value; /diagnostics shows it
    # (pump_timeout_voltage_v).
    pump_timeout_voltage: auto
    # [m] sigma of the measured gap [read-only]
    sensor_height_noise: 5.0e-05
    # [m/s] sigma of the measured velocity [read-only]: the robot takes its velocity as the
    # least-squares slope of 20 gap readings at 1 kHz, whose sigma is
    # sqrt(12 / (N (N^2 - 1))) sigma_h / T = 1.939 mm/s (evie_sim_node.sensors.slope_noise)
    sensor_velocity_noise: 1.939e-3
    # [Hz] /evie/state rate; 0 = every step [read-only]
    sensor_rate_hz: 0.0
    # [s] delay of /evie/state behind the sample it stamps [read-only]
    sensor_latency: 0.0
    # --- the gap sensor's faults (evie_sim_node.sensor_faults; all off by default). The sensor
    # reads at 1 kHz; /evie/state gives its newest reading and the slope of its last 20, so a
    # fault in one reading shows in the velocity for 20 ms. Drawn from the run's seed, apart
    # from the noise: with every fault off a run is the same to the bit. [read-only]
    # [-] probability that a gap reading is a multipath echo, off by +-sensor_spike_size
    # (equal odds); 0 = none
    sensor_spike_rate: 0.0
    # [m] how far a multipath reading is off
    sensor_spike_size: 0.005
    # [1/s] dropouts (no echo) per second of good readings, on average (exponential
    # intervals); 0 = none. While the newest reading, or half the slope's, is missing,
    # /evie/state reports height +inf and velocity NaN (REP 117's "no return")
    sensor_dropout_rate: 0.0
    # [s] length of each dropout
    sensor_dropout_length: 0.1
    # [s] sim times at which the reading sticks (repeats the reading before, bit for bit),
    # one per length below; a length 0 is no episode (ROS 2 gives an empty list no type)
    sensor_stuck_times: [0.0]
    # [s] length of each stuck episode
    sensor_stuck_lengths: [0.0]
    # [s] sim time from which every reading is sensor_bias_step off (a transducer shifted in
    # a bump)
    sensor_bias_time: 0.0
    # [m] offset of the readings from sensor_bias_time on; 0 = none
    sensor_bias_step: 0.0
    # [m] largest reading (a farther surface reads this); 0 = no limit
    sensor_max_range: 0.0
    # [N] largest |force| apply_force accepts, in sum over the pushes and force steps acting
    # at once; safety limit 50 N (ten times the paper's 5 N test push) unless
    # allow_unsafe_limits
    max_push_force: 50.0
    # [s] longest push apply_force accepts
    max_push_duration: 10.0
    # take a pump_timeout_voltage or a max_push_force beyond its safety limit (above), with a
    # warning in the log; false refuses them in one line [read-only]
    allow_unsafe_limits: false
    # [s] wall time [read-only]; in lockstep, re-publish the current sample when no command
    # came for this long, for nodes that joined after it was published; 0 = never (the
    # stack sets 0: its start handshake loses no sample, and a bag holds each sample once)
    lockstep_republish_period: 0.5
    # [s] wall time between /diagnostics messages [read-only]
    diagnostics_period: 1.0
    # header frame_id of published messages [read-only]
    frame_id: "surface"
    # changes of the plant during the run, nobody told (a worn pump, another hull): each
    # "<time s> <name>=<value> ..." with plant parameter names below, e.g. "10.0 gf_s=1.5";
    # each acts from the first step at or after its time [read-only]
    plant_changes: []
    # who may feed /evie/pump_cmd: "" = lock onto the first publisher whose message is accepted
    # (re-locks when it leaves the graph), "*" = any, or a node name (/ns/name with a
    # namespace); other publishers' messages are counted as foreign in /diagnostics and
    # dropped undecoded [read-only]
    pump_cmd_source: ""
    # start stepping at once; false = publish nothing and ignore pump commands until /evie_sim/start (evie_msgs/StartSimulation), then start once the endpoints it names have matched [read-only]
    autostart: true
    # [s] sim time of the last step: the plant stops there and ignores pump commands from then on; 0 = never [read-only]
    end_time: 0.0
    # [s] wall time; once the endpoints have matched here, wait this long before the first sample (DDS matches each side on its own: the remote reader of a matched writer may still be matching) [read-only]
    start_settle: 0.25
    # [s] wall time; after /evie_sim/start, start anyway once this long has passed, naming the unmatched endpoints [read-only]
    start_match_timeout: 5.0
    # --- plant (evie_model.plant_params.PlantParams; docs/design.md's defaults)
    # - mass and geometry
    # [kg] moving mass
    mass: 0.3
    # [kg] heave added mass
    added_mass: 1.18
    # [m] plate long axis
    plate_length: 0.2
    # [m] plate short axis
    plate_width: 0.12
    # [m^2] plate area at which the ground-force curve is defined
    reference_area: 0.01884955592153876
    # - pump
    # [N/V^2] pump thrust coefficient, T = k_T V^2
    k_thrust: 0.00243
    # [V] reference voltage of the ground-force curves
    v_ref: 12.0
    # [V] lowest pump voltage (commands below are clamped)
    v_min: 0.0
    # [V] highest pump voltage (commands above are clamped)
    v_max: 15.0
    # - weight
    # [N] weight minus buoyancy, positive toward the surface
    net_weight: 0.56
    # - drag
    # squeeze_quadratic | linear | quadratic | mixed
    drag_model: "squeeze_quadratic"
    # [N s/m] linear drag Z_w (linear, mixed)
    drag_linear: 1.0
    # [N s^2/m^2] quadratic drag Z_ww
    drag_quadratic: 11.3
    # [N s m^2] squeeze-film coefficient c0 in c0/(h+hc)^3
    squeeze_c0: 1.5e-07
    # [m] squeeze-film gap offset hc
    squeeze_hc: 0.0005
    # - ground force Fg = k_T V^2 (A/A_ref) phi(h)
    # ground-force family: jet | forward | table
    ground_force: "jet"
    # [-] pressure-cushion amplitude Pc
    gf_pc: 2.0
    # [m] pressure-cushion decay length lp
    gf_lp: 0.0025
    # [-] suction amplitude S
    gf_s: 1.0
    # [m] suction length ls
    gf_ls: 0.006
    # [-] fountain amplitude Ff
    gf_ff: 0.15
    # [m] fountain centre hf
    gf_hf: 0.045
    # [m] fountain width wf
    gf_wf: 0.015
    # [-] surface roughness factor eps_r (0 smooth)
    roughness: 0.0
    # [-] roughness at which roughness_gain is defined
    roughness_ref: 0.008
    # [-] roughness modifier gain
    roughness_gain: 0.25
    # [m] roughness modifier pivot height
    roughness_h: 0.008
    # [m] roughness modifier width
    roughness_w: 0.004
    # [m/s] forward speed (forward family)
    forward_speed: 0.5
    # [m/s] speed at which forward_zero_crossing holds
    forward_speed_ref: 0.5
    # [m] film/suction zero crossing at forward_speed_ref
    forward_zero_crossing: 0.0015
    # CSV (h [m], fg [N]) of the table family
    ground_force_table: ""
    # [V] voltage at which the table was measured
    table_voltage: 12.0
    # - contact and travel limit
    # [N/m] contact spring below h = 0
    contact_stiffness: 50000.0
    # [N s/m] contact damper below h = 0
    contact_damping: 200.0
    # [m] rig travel limit (a stop like the contact); 0 = none
    travel_limit: 0.0
