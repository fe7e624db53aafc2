"""What every layer above the core shares: ``settings`` (a setting defined
once: its check, error and option), ``io`` (atomic files, YAML with named
errors), ``shipped`` (the files the package carries), ``ros_msgs`` (the ROS 2
message schemas the MCAP files use)."""
