# Ground truth of the simulated plant, for identification and evaluation.
# Forces are vertical, positive away from the surface.

# Bits of sensor_fault: what was wrong with the gap sensor's /evie/state sample of this
# instant. The sensor reads at 1 kHz; a sample's height is its newest reading, its velocity
# the slope of its last 20, so a bad reading shows in the velocity of two 100 Hz samples.
uint8 SENSOR_SPIKE = 1      # a multipath reading in the slope's window (the height if newest)
uint8 SENSOR_DROPOUT = 2    # no echo: the sample reports height +inf, velocity NaN
uint8 SENSOR_STUCK = 4      # a frozen reading in the slope's window (the height if newest)
uint8 SENSOR_BIAS = 8       # the readings carry the bias step
uint8 SENSOR_CAPPED = 16    # the newest reading is capped at the sensor's maximum range

# stamp: time of the physical sample (sim time)
std_msgs/Header header

float64 height              # [m] true gap to the surface
float64 velocity            # [m/s] true dh/dt
float64 ground_force        # [N] ground-effect force Fg(h, V)
float64 drag_force          # [N] hydrodynamic drag Fd(h, w)
float64 jet_force           # [N] direct jet thrust Fj(V) = k_T V^2 (pushes away from the surface)
float64 external_force      # [N] applied disturbance F_ext (pushes, buoyancy changes)
float64 contact_force       # [N] contact spring-damper force (0 while h > 0)
float64 net_weight          # [N] weight minus buoyancy, acting toward the surface
float64 pump_voltage        # [V] voltage actually applied to the pump (after limits)
uint8 sensor_fault          # SENSOR_* bits of the /evie/state sample stamped like this one
                            # (0: none, or no sample at this instant)
float64 measured_height_error    # [m] that sample's height minus the true height
                                 # (NaN: no sample at this instant, or no echo)
float64 measured_velocity_error  # [m/s] that sample's velocity minus the true velocity (NaN: idem)
