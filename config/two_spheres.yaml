# Verification scene: two spheres on the solid floor of level 1, the vessel at rest.
# With speed, tilts and eccentricity all zero the vessel frame K_l coincides with the inertial frame K_g
# (model.md Eq. 6-7 give r = 0 and A = I at phase 0), so the floor of level 1 is the plane
# z = geometry.base_height_m = 0.05 m and a resting sphere of radius 0.01 m has z = 0.06 m.
# Sphere 0 starts at x = -0.05 m moving +x at 0.5 m/s towards sphere 1 at rest at x = +0.05 m
# (centres 0.1 m apart, gap 0.08 m): they meet after 0.16 s, well inside the 0.5 s run, so the
# restitution and friction of a particle-particle contact and rolling on the floor can be checked.
# Parameters not written here take their defaults (the paper's setting).
tsm_sim:
  ros__parameters:
    machine:
      speed_rpm: 0.0           # vessel at rest
      alpha_deg: 0.0
      beta_deg: 0.0
      eccentricity_m: 0.0
    feed:
      mode: none               # no feed: only the particles below
    particles:
      # 7 numbers per particle: x, y, z [m], vx, vy, vz [m/s], radius [m] (inertial frame, zero spin)
      initial: [-0.05, 0.0, 0.06, 0.5, 0.0, 0.0, 0.01,
                0.05, 0.0, 0.06, 0.0, 0.0, 0.0, 0.01]
    solver:
      duration_s: 0.5          # [s]
