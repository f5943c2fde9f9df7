# ackermann_msgs/msg/AckermannDriveStamped: an AckermannDrive with a time stamp.
std_msgs/Header header
AckermannDrive drive
