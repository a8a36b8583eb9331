# Paper-literal variant of ngsim.yaml: the controller uses eq. (19) as printed,
# e_dot(k) = v_{i-1} - v_i - h_d u_i(k-1), instead of the default exact solution of eq. (16).
# At T = 0.1 s that recursion is unstable for w h_d > 0.913, i.e. in ACC (w h_d = 1.45, spectral
# radius 1.674, `ecu-sim analyze`): whenever a follower is in ACC its command grows until it
# saturates at the AccelCmd signal range (+-32.767 m/s^2). Everything else is as in ngsim.yaml.
# The paper's experiment (Gong et al. 2019, section V): a leader replaying NGSIM I-80
# lane-3 speeds and 9 CACC-DIFT followers, T = 0.1 s, Table 1 parameters, h_d = 1 s, L = 5 m.
# The platoon starts at the leader's first speed (11.63 m/s), spaced h_d v0 + L, because the
# real I-80 profile never reaches the paper's 25 m/s (scenarios/data/README.md).
name: ngsim-dift-literal
seed: 1
dt: 0.1
duration: 240.0
platoon:
  followers: 9
  vehicle_length: 5.0
  # no actuator limits: the diverging commands are applied as printed (up to the AccelCmd range)
  accel_min: null
  accel_max: null
leader:
  profile: data/ngsim_i80_leader.csv
controller:
  policy: dift            # dift | fift
  discretisation: literal # the paper's eq. 19 as printed (unstable in ACC at T = 0.1 s)
  h_d: 1.0
  L: 5.0
  w: {CACC1: 0.8, CACC2: 0.8, CACC3: 0.9, ACC: 1.45}
channel:
  # Distance-dependent delivery ratio (Nakagami m = 3) with ambient interference: the paper
  # only says "a statistical model ... a function of distance" (its ref. [14]). R = 40 m and
  # 1 % loss per other transmitter within 100 m make one-hop links fail ~10 % and two-hop
  # links ~25 % of the time at the platoon's spacings, so every mode occurs.
  loss: {model: distance, range_m: 40.0, m: 3, interference: 0.01, interference_range_m: 100.0}
  outages: []
bus:
  interface: hub
timing:
  mode: lockstep
dbc: ../dbc/platoon.dbc
