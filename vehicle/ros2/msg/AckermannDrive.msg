# ackermann_msgs/msg/AckermannDrive: a drive command for a car with Ackermann steering.
# The steering angle is that of a virtual front wheel at the middle of the front axle;
# positive turns left.  Zero velocity, acceleration or jerk means "as fast as you can".
float32 steering_angle           # rad
float32 steering_angle_velocity  # rad/s
float32 speed                    # m/s, negative = reverse
float32 acceleration             # m/s^2
float32 jerk                     # m/s^3
