# Faults in real time (docs/faults.md): the plant sends step k at t0 + k x 0.1 s on the wall clock
# and never waits; the supervisor acts on a process half a period (50 ms) before the fault's step.
# The channel has no loss of its own, so the mode changes below come from the faults (and from
# deadline misses if the machine is too slow: summary.json timing.deadline_misses).
#    3 s, 3 s: v2v_delay 0.35 s. The channel forwards every BSM 0.35 s late. An ECU takes a V2V
#              frame only if it arrived at most 1.5 periods (0.15 s) before SIM_Sync and carries
#              the counter of step k-1 or k-2, so the late frames are rejected (v2v_rejected,
#              ECU_Status.RejectedFrames = 2): every follower falls to ACC from 3.1 s to about
#              6.4 s (frames of the window's last steps still come late after its end, and
#              overwrite fresh ones).
#    8 s, 3 s: v2v_delay 0.04 s, within the freshness: no mode change.
#   14 s, 1 s: ecu_hang of ECU 4 (SIGSTOP at 13.95 s, SIGCONT at 14.95 s on the plant's clock).
#              The plant holds vehicle 4's command for 0.3 s, then brakes it (command_missing,
#              fallback_decel); 5 loses hop 1 (CACC3), 6 hop 2 (CACC2). ECU 4 then reads what
#              queued up, answers only the newest step (14.9 s: SIGCONT comes half a period
#              early, so 9 of the 10 steps are missed) and ramps from the applied acceleration.
#   18 s:      ecu_crash of ECU 9 (SIGKILL). Vehicle 9: hold 0.3 s, then 2 m/s^2 to standstill.
#              (The last vehicle: a crash further up puts its follower in CACC3, which feeds
#              forward i-2's acceleration while i-1 brakes; with ECU 7 crashed at 18 s,
#              vehicle 8 comes within 0.2 m of vehicle 7. See docs/faults.md.)
# v2v_delay acts only in real time; `ecu-sim twin` runs the other faults on the simulated clock.
# Expected: no collision.
name: faults-realtime
seed: 1
dt: 0.1
duration: 30.0
platoon: {followers: 9, vehicle_length: 5.0}
leader: {profile: data/ngsim_i80_leader.csv}
# The paper's L = 5 m equals the 5 m vehicle length: a 0 m standstill gap, so any stop to
# standstill ends in contact. L = 7 m leaves a 2 m gap at standstill.
controller: {policy: dift, discretisation: exact, h_d: 1.0, L: 7.0}
channel:
  loss: {model: perfect}
faults:
  - {kind: v2v_delay, delay: 0.35, start: 3.0, duration: 3.0}
  - {kind: v2v_delay, delay: 0.04, start: 8.0, duration: 3.0}
  - {kind: ecu_hang, vehicle: 4, start: 14.0, duration: 1.0}
  - {kind: ecu_crash, vehicle: 9, start: 18.0}
failsafe:
  plant: {hold_s: 0.3, decel: 2.0, jerk: 2.5}
  ecu: {sensor_timeout_s: 0.5, decel: 2.0, max_jerk: 2.5}
bus: {interface: hub}
timing: {mode: realtime, speedup: 1.0}
dbc: ../dbc/platoon.dbc
