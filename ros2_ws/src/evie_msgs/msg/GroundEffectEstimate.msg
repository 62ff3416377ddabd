# Onboard estimate of the vertical state and the ground-effect forces,
# from the lifted N4SID observer that measures only height and velocity.

uint8 STATUS_OK = 0         # estimates follow fresh measurements
uint8 STATUS_STALE = 1      # no measurement for sensor_timeout: prediction only
uint8 STATUS_DEGRADED = 2   # measurements arrive but some were rejected or innovations are large
uint8 STATUS_MISMATCH = 3   # the online model check says the model no longer fits the robot:
                            # the estimates (and a controller designed on the model) are suspect

# stamp: time of the measurement sample the estimate corresponds to
std_msgs/Header header

uint8 status                # one of STATUS_*
float64 height              # [m] estimated gap to the surface
float64 velocity            # [m/s] estimated dh/dt
float64 ground_force        # [N] estimated ground-effect force Fg, positive away from the surface
float64 drag_force          # [N] estimated drag Fd, positive away from the surface
float64 innovation_height   # [m] last measured minus predicted height
float64 innovation_velocity # [m/s] last measured minus predicted velocity
float64 external_force      # [N] known external force over the step that ended at the sample
                            # (the observer's input, positive away); NaN: the observer has none
# One standard deviation of each estimate: the observer's own error covariance combined with
# the model's error as identify measured it on held-out data. NaN where unknown.
float64 height_std          # [m]
float64 velocity_std        # [m/s]
float64 ground_force_std    # [N]
float64 drag_force_std      # [N]
float64 model_check         # [-] the online model check's statistic over its threshold at the
                            # last filtered sample (>= 1: STATUS_MISMATCH); 0 while it warms up
