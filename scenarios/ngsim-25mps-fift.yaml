# The paper's initial condition (section V.A: v_i(0) = 25 m/s, spacing h_d v + L = 30 m) on a
# SYNTHETIC lead-in: the leader's speed blends from 25 m/s down to the NGSIM profile's first
# speed (11.63 m/s) over 20 s (raised cosine, peak deceleration 13.37 pi / 40 = 1.05 m/s^2, about
# the NGSIM profile's own largest |a| of 1.15 m/s^2), then the NGSIM data follow unchanged. The
# first 20 s are NOT NGSIM data. Everything else is as in ngsim-fift.yaml; duration = 20 s + 240 s.
# The CACC-FIFT baseline of the paper's experiment (Gong et al. 2019, section V): a leader replaying NGSIM I-80
# lane-3 speeds and 9 CACC-FIFT followers, T = 0.1 s, Table 1 parameters, h_d = 1 s, L = 5 m.
# The platoon starts at the lead-in's first speed, 25 m/s, spaced h_d v0 + L = 30 m (initial_speed and
# initial_spacing null = that equilibrium); the real I-80 profile never reaches 25 m/s (scenarios/data/README.md).
name: ngsim-fift-25mps
seed: 1
dt: 0.1
duration: 260.0          # 20 s synthetic lead-in + the 240 s NGSIM profile
platoon:
  followers: 9
  vehicle_length: 5.0
leader:
  profile: data/ngsim_i80_leader.csv
  lead_in: {from_speed: 25.0, duration: 20.0}   # synthetic, not NGSIM data
controller:
  policy: fift            # the CACC-FIFT baseline: ACC as soon as any expected link is lost
  discretisation: exact   # exact | literal (the paper's eq. 19 as printed; unstable for ACC)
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
