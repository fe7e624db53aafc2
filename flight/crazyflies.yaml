# Crazyswarm2 fleet file (crazyflies.yaml). The default: 10 emulated Crazyflies on loopback UDP
# (drake-mfc emulate / upload --emulate), standing on the floor 0.3 m apart, so the whole pipeline
# runs on any machine. For real drones put your radio URIs here (radio://0/80/2M/E7E7E7E7xx).
robots:
  cf01:
    enabled: true
    uri: udp://127.0.0.1:19850
    initial_position: [-0.60, -0.15, 0.0]
    type: cf21
  cf02:
    enabled: true
    uri: udp://127.0.0.1:19851
    initial_position: [-0.30, -0.15, 0.0]
    type: cf21
  cf03:
    enabled: true
    uri: udp://127.0.0.1:19852
    initial_position: [0.00, -0.15, 0.0]
    type: cf21
  cf04:
    enabled: true
    uri: udp://127.0.0.1:19853
    initial_position: [0.30, -0.15, 0.0]
    type: cf21
  cf05:
    enabled: true
    uri: udp://127.0.0.1:19854
    initial_position: [0.60, -0.15, 0.0]
    type: cf21
  cf06:
    enabled: true
    uri: udp://127.0.0.1:19855
    initial_position: [-0.60, 0.15, 0.0]
    type: cf21
  cf07:
    enabled: true
    uri: udp://127.0.0.1:19856
    initial_position: [-0.30, 0.15, 0.0]
    type: cf21
  cf08:
    enabled: true
    uri: udp://127.0.0.1:19857
    initial_position: [0.00, 0.15, 0.0]
    type: cf21
  cf09:
    enabled: true
    uri: udp://127.0.0.1:19858
    initial_position: [0.30, 0.15, 0.0]
    type: cf21
  cf10:
    enabled: true
    uri: udp://127.0.0.1:19859
    initial_position: [0.60, 0.15, 0.0]
    type: cf21
robot_types:
  cf21:
    motors: default
    big_quad: false
    battery: {voltage_warning: 3.8, voltage_critical: 3.7}
all:
  firmware_params:
    commander: {enHighLevel: 1}
    stabilizer: {estimator: 2, controller: 2}
