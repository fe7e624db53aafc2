# Crazyswarm2 fleet file (crazyflies.yaml). The default: 10 emulated Crazyflies on loopback UDP
# (drake-mfc emulate / upload --emulate), standing on the floor 0.5 m apart, so the whole pipeline
# runs on any machine. For real drones put your radio URIs here (radio://0/80/2M/E7E7E7E7xx).
robots:
  cf01:
    enabled: true
    uri: udp://127.0.0.1:19850
    initial_position: [-1.00, -0.25, 0.0]
    type: cf21
  cf02:
    enabled: true
    uri: udp://127.0.0.1:19851
    initial_position: [-0.50, -0.25, 0.0]
    type: cf21
  cf03:
    enabled: true
    uri: udp://127.0.0.1:19852
    initial_position: [0.00, -0.25, 0.0]
    type: cf21
  cf04:
    enabled: true
    uri: udp://127.0.0.1:19853
    initial_position: [0.50, -0.25, 0.0]
    type: cf21
  cf05:
    enabled: true
    uri: udp://127.0.0.1:19854
    initial_position: [1.00, -0.25, 0.0]
    type: cf21
  cf06:
    enabled: true
    uri: udp://127.0.0.1:19855
    initial_position: [-1.00, 0.25, 0.0]
    type: cf21
  cf07:
    enabled: true
    uri: udp://127.0.0.1:19856
    initial_position: [-0.50, 0.25, 0.0]
    type: cf21
  cf08:
    enabled: true
    uri: udp://127.0.0.1:19857
    initial_position: [0.00, 0.25, 0.0]
    type: cf21
  cf09:
    enabled: true
    uri: udp://127.0.0.1:19858
    initial_position: [0.50, 0.25, 0.0]
    type: cf21
  cf10:
    enabled: true
    uri: udp://127.0.0.1:19859
    initial_position: [1.00, 0.25, 0.0]
    type: cf21
robot_types:
  cf21:                      # Lighthouse or Loco positioning: the estimator positions itself
    motion_capture:
      enabled: false
    big_quad: false
    battery:
      voltage_warning: 3.8   # V: warned before take-off
      voltage_critical: 3.7  # V: refused before take-off
  cf21_mocap:                # positioned by the lab's motion-capture system (extpose streamed in flight)
    motion_capture:
      enabled: true
      marker: default_single_marker
      dynamics: default
    big_quad: false
    battery:
      voltage_warning: 3.8
      voltage_critical: 3.7
    firmware_params:
      locSrv:
        extPosStdDev: 1.0e-3
        extQuatStdDev: 0.05
all:
  firmware_logging:          # read by Crazyswarm2; drake-mfc logs its own pose/battery/supervisor block
    enabled: false
    default_topics:
      pose:
        frequency: 10        # Hz
  firmware_params:           # applied in this order: all, then the robot's type, then the robot
    commander:
      enHighLevel: 1         # deprecated in current firmware: set only where the drone still has it
    stabilizer:
      estimator: 2           # 1: complementary, 2: Kalman
      controller: 2          # 1: PID, 2: Mellinger
    kalman:
      resetEstimation: 1
  broadcasts:                # how a start on a shared radio is repeated (Crazyswarm2's settings)
    num_repeats: 15
    delay_between_repeats_ms: 1
# drake-mfc only (Crazyswarm2 keeps it in motion_capture.yaml): the system for cf21_mocap robots,
# overridden by upload --mocap TYPE@HOST
# motion_capture: {type: vicon, hostname: 192.168.1.10}
