# V2V faults on the NGSIM run (docs/faults.md). The channel has no loss of its own (perfect), so
# every mode change below comes from a fault. A follower's mode at step k comes from the BSMs of
# step k-1 (alpha: a fresh valid frame from i-1, beta: from i-2), so each reaction shows one step
# (0.1 s) after the fault's edge.
#   10 s, 5 s: link_down 2 -> 3. Vehicle 3 loses alpha and keeps beta (1 -> 3): CACC1 -> CACC3
#              (DIFT) until 15.1 s. Vehicle 4 still hears 2 and 3: it stays in CACC1.
#   25 s, 3 s: v2v_blackout. Every follower goes to ACC (0, 0) at 25.1 s; vehicle 1 back to CACC2,
#              the others to CACC1 at 28.1 s.
#   40 s, 10 s: burst_loss on every link (Gilbert-Elliott: good -> bad 0.1, bad -> good 0.3 per
#              step, all lost in bad, none in good: 25 % loss in bursts of 3.3 steps on average).
#              Modes flicker between CACC1, CACC2, CACC3 and ACC until 50.1 s.
# Expected: no fail-safe reaction (the radar and the commands are untouched), no collision.
name: faults-v2v
seed: 1
dt: 0.1
duration: 60.0
platoon: {followers: 9, vehicle_length: 5.0}
leader: {profile: data/ngsim_i80_leader.csv}
# The paper's L = 5 m equals the 5 m vehicle length: a 0 m standstill gap, so any stop to
# standstill ends in contact. L = 7 m leaves a 2 m gap at standstill.
controller: {policy: dift, discretisation: exact, h_d: 1.0, L: 7.0}
channel:
  loss: {model: perfect}
faults:
  - {kind: link_down, src: 2, dst: 3, start: 10.0, duration: 5.0}
  - {kind: v2v_blackout, start: 25.0, duration: 3.0}
  - {kind: burst_loss, start: 40.0, duration: 10.0, p_good_to_bad: 0.1, p_bad_to_good: 0.3}
failsafe:
  plant: {hold_s: 0.3, decel: 2.0, jerk: 2.5}
  ecu: {sensor_timeout_s: 0.5, decel: 2.0, max_jerk: 2.5}
bus: {interface: hub}
timing: {mode: lockstep}
dbc: ../dbc/platoon.dbc
