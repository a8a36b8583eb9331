# The NGSIM experiment of ngsim.yaml (leader replaying NGSIM I-80 lane-3 speeds, 9 followers,
# T = 0.1 s, the same channel and seed) with the CACC of Ploeg et al. (ITSC 2011) instead of
# CACC-DIFT: one-vehicle look-ahead, Plexe's PLOEG gains (docs/controllers.md). The platoon
# starts at the leader's first speed, spaced h v0 + L with Ploeg's h = 0.5 s.
name: ngsim-ploeg
seed: 1
dt: 0.1
duration: 240.0
platoon:
  followers: 9
  vehicle_length: 5.0
leader:
  profile: data/ngsim_i80_leader.csv
controller:
  type: ploeg             # cacc-dift (default) | ploeg | package.module:Class | an entry point name
  L: 5.0
  params: {kp: 0.2, kd: 0.7, h: 0.5}   # Ploeg's gains (1/s^2, 1/s) and time headway (s)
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
