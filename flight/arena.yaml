# drake-mfc arena: how the swarm's box and clock map to the flight arena, and the
# limits every plan is checked against (drake_mfc/flight/config.py documents each key).
metres_per_unit: 1.0        # a swarm position p flies at origin + metres_per_unit * p (the 4 x 4 box -> 4 m x 4 m)
origin: [0.0, 0.0]          # arena x, y (m) of the swarm point (0, 0)
altitude: 1.0               # flight height (m); the trajectory is flown there
seconds_per_unit: 0.5       # seconds of flight per unit of swarm time (an epoch of 2 units = 1 s)
bounds:                     # the plan must stay inside (m)
  low: [-2.3, -2.3, 0.0]
  high: [2.3, 2.3, 2.0]
v_max: 1.0                  # m/s, checked on the fitted polynomials (community limit about 1 m/s)
a_max: 2.0                  # m/s^2
j_max: 10.0                 # m/s^3, the pieces' largest jerk
separation:                 # every pair, at every instant, planned and flown: outside each other's ellipsoid
  horizontal: 0.3           # m (the firmware's and Crazyswarm2's collision-avoidance radii: 0.3, 0.3, 0.9)
  vertical: 0.9             # m, longer: a Crazyflie's downwash reaches far below it
takeoff: {height: 1.0, duration: 3.0}   # height = altitude; seconds
landing: {height: 0.0, duration: 3.0}
epochs_per_piece: 2         # decision epochs per Poly4D piece (60 epochs -> 30 pieces; at most 31 fit the memory)
fit_tolerance: 0.08         # m, largest allowed distance between the flown polynomials and the simulation
fit_smoothing: 0.001        # weight of the integrated squared acceleration in the fit (0: plain least squares)
fit_continuity: auto        # auto | acceleration | jerk | snap: continuous at every joint, zero at start and end
                            # (the firmware turns jerk into the rate setpoint: a jump kicks the motors); auto:
                            # jerk, else acceleration where only that passes every check (the firmware check
                            # refuses the default plan's: 72,345 of 65,535 at a joint); snap costs the default
                            # plan a fit error of 0.079 m
speed_margin: 0.3           # the potential field's speed limit is speed_margin * v_max (0.3 m/s): the
                            # open-loop drones start at that speed from hover, which a trajectory starting at
                            # rest follows within the fit tolerance only for a gentle limit
c_rep_min: 0.03             # a plan's potential field repels at least this strongly (the paper's swarm
                            # scenarios use 0.001 for hundreds of simulated agents: ten drones would pass
                            # 0.19 m apart); 0.03 keeps the default fleet 0.46 m apart
check_rate: 100             # Hz at which the pieces are checked (>= 100)
ramp_duration: 2.0          # s: the swarm's clock speeds up from hover (and slows into it at the end) with
                            # the firmware's rest-to-rest blend: no jump in velocity, acceleration or jerk
trajectory_format: auto     # auto (Poly4D when the pieces fit its 31, else compressed) | poly4d | compressed
closed_loop:                # the plan flown through RotorPy's Crazyflie with an SE(3) controller
  enabled: true             # --no-check skips it for one run
  rate: 100                 # Hz, controller and model step
  max_tracking_error: 0.05  # m, largest distance from the reference (< flight.tracking_tolerance; twice
                            # this is what the separation budget allows for tracking under --no-check)
  max_motor: 0.9            # fraction of the motors' top speed the commands may reach (1: saturated)
  max_tilt: 35              # degrees from upright
  max_motor_command: 1.0    # fraction of 65535 the firmware's own controller may command a motor (flown too,
                            # its jerk feed-forward included; 1: refused only when a motor saturates)
preflight:                  # checked on board before any motor turns (upload --start)
  position_tolerance: 0.05  # m: each drone's estimate within this of its fleet initial_position
  settle_timeout: 10.0      # s to wait for the Kalman estimator to settle after its reset
  settle_variance: 0.001    # m^2: position variances below this and steady (cflib's own example uses 0.001)
flight:                     # watched in flight (upload --start)
  tracking_tolerance: 0.3   # m: a drone whose estimate leaves its plan by more lands everyone
  log_rate: 20              # Hz: every drone's pose, battery and supervisor state are logged this often
  link_timeout: 1.0         # s: a drone whose log stream is older than this has lost its link
  max_start_spread: 0.1     # s: largest spread of the start packets over the fleet (measured where no broadcast)
  fleet_minimum: 0.5        # closed loop: a drone whose battery falls below voltage_critical lands alone while at
                            # least this fraction of the fleet still flies; below it everyone lands
