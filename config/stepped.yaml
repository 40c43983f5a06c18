# A stepped vessel (model.md section 3): each level has its own radius, level 1 (bottom) first, shrinking
# by 50 mm per level towards the top. The ledge between two radii is a flat annulus. Everything else
# is the paper's continuous setting (paper_continuous.yaml).
# Doubles always carry a decimal point: ROS 2 parameters are strictly typed (80 is an integer).
tsm_sim:
  ros__parameters:
    machine:
      speed_rpm: 50.0          # [paper] optimum main shaft speed [rpm]
      alpha_deg: 1.0           # [paper] optimum plate tilt alpha [deg]
      beta_deg: 0.65           # [paper] optimum plate tilt beta [deg]
      eccentricity_m: 0.04     # [paper] best near 40 mm [m]
      plate_u_m: 0.15          # plate dimension u [m], not in the paper
      plate_e_m: 0.10          # plate dimension e [m], not in the paper
      ramp_time_s: 0.5         # alpha/beta/eccentricity changes ramp over this time [s]
      speed_ramp_time_s: 0.5   # a speed change accelerates the drive linearly over this time [s]
      phase0_rad: 0.0          # initial phase [rad]
      motion: tumbling         # the body does not turn about its own axis (spinning: Eq. 7 as written)
    geometry:
      levels: 5                # [paper] M = 5 levels (an integer parameter)
      radius_m: [0.8, 0.75, 0.7, 0.65, 0.6]   # stepped: one radius per level [m], level 1 first
      base_height_m: 0.05      # h0: level 1's floor above O' [m]
      level_height_m: 0.20     # H [m]
      inlet_radius_m: 0.10     # central inlet in the lid [m]
      inlet_tube_height_m: 0.3 # capped feed tube on the inlet, the nozzle inside it (not in the paper)
      outlets_per_level: 2     # at phi' = 0 and 180 deg
      outlet_width_deg: 20.0   # angular width of each outlet [deg]
      outlet_height_m: 0.06    # outlet height above the deck [m]
    mesh:
      model: reduced_hole      # [paper Eq. 14-16] fast deck model; 'geometric' is the accurate reference
      clearance_ratio: 0.8     # [paper] b = 0.8 w
      half_width_mm: [11.0, 13.0, 15.0, 17.0]   # [paper] w per deck [mm], level 2 (bottom deck) first
      w_over_g: 1.0            # [paper] w/g = 1
    particles:
      density: 2500.0          # glass [kg/m^3], not given in the paper
      radii_mm: [10.0, 12.0, 14.0, 16.0, 18.0]  # [paper] size classes [mm]
      counts: [1210, 832, 611, 467, 363]        # [paper] 3,483 particles in all
      initial: []              # no explicit particles: the feed supplies them
    feed:
      mode: continuous         # [paper] continuous screening
      rate: 147.0              # [paper] 147 particles/s with the 30 mm nozzle
      rate_from_nozzle: false  # use feed.rate as given (true: Beverloo scaling from the nozzle radius)
      nozzle_radius_mm: 30.0   # [paper] 30 mm nozzle [mm]
      drop_height_m: 0.2       # free fall before entering: initial downward speed sqrt(2 g h) [m]
      nozzle_gap_m: 0.05       # nozzle exit above the lid [m]
    contact:
      particle:
        stiffness: 1.0e5       # k [N/m]: t_c about 0.7 ms for 10 mm glass
        restitution: 0.8       # e
        friction: 0.3          # mu
      wall:                    # walls, decks, floor and lid
        stiffness: 1.0e5       # k_w [N/m]
        restitution: 0.8       # e_w
        friction: 0.3          # mu_w
      slip_speed: 0.01         # Coulomb regularisation speed [m/s]
      limit_force: false       # the normal force may pull slightly at the end of a contact (linear law)
      auto_stiffness: true     # stiffer contacts where the operating point's impacts need them (none by default)
      exact_restitution: true  # damping computed for the step and integrator: impacts return e exactly
    solver:
      integrator: velocity_verlet  # default; position_verlet is the paper's Eq. 22
      dt: 0.0                  # 0 = automatic: t_c / dt_divisor
      dt_divisor: 10.0
      skin_ratio: 1.6          # Verlet skin over the smallest radius (rebuilds every ~27 steps)
      gravity: 9.81            # [m/s^2]
      duration_s: 15.0         # [paper] c reaches steady state in 10-20 s [s]
      report_interval_s: 0.1   # [s]
      window_s: 5.0            # sliding window for the windowed efficiency [s]
      counting: levels         # c counts the particles in each level plus those that left it (or: outlets)
      seed: 1
      real_time_factor: 0.0    # 0 = as fast as possible (headless); 1.0 = wall clock
    publish:                   # the node's topics (tsm-sim node); rates per simulated second
      pose_rate_hz: 30.0       # /tsm/machine_pose [Hz]
      counts_rate_hz: 10.0     # /tsm/level_counts [Hz]
      particles_rate_hz: 10.0  # /tsm/particles [Hz], built only while someone subscribes
      markers_rate_hz: 0.0     # /tsm/machine_markers re-send [Hz], 0 = once (latched) and after a reset
      clock: true             # publish the simulated time on clock
      frame_prefix: ""        # TF frames <prefix>vessel, <prefix>level_<k>
      particles_reliability: reliable   # QoS of /tsm/particles: reliable or best_effort
    security:                  # who may change the running node
      lock: false              # true: refuse every parameter set except the keys in writable
      writable: ""             # comma-separated live keys that stay writable under lock
