"""What the process takes from its host: the CAN bus, real-time scheduling, sd_notify."""
