# Bus and frame faults on the NGSIM run (docs/faults.md), lockstep.
#   10 s, 2 s: frame_corrupt ECU_AccelCmd_3 (ECU 3 flips 1 bit of every command; the E2E CRC fails).
#              The plant rejects each one (crc_reject, PLANT_CmdMonitor.RejectedCmds), holds
#              vehicle 3's last acceleration for 0.3 s (command_missing), then ramps it at
#              2.5 m/s^3 to -2 m/s^2 (fallback_decel). At 12 s the commands pass again
#              (command_restored); ECU 3 saw the plant apply something else, so it starts from the
#              applied value (transfer_on ... transfer_off, no jump).
#   20 s, 2 s: frame_corrupt V2V_BSM_5. The channel forwards the bad frames; ECU 6 rejects hop 1 and
#              ECU 7 hop 2 (ECU_Status.RejectedFrames): 6 goes CACC1 -> CACC3, 7 CACC1 -> CACC2,
#              one step after the edges.
#   30 s, 1 s: frame_drop PLANT_Radar_7. ECU 7 dead-reckons the range for 0.5 s (radar_hold_on),
#              then goes to FAULT and ramps to -2 m/s^2; when the radar returns it leaves FAULT
#              and ramps from the applied acceleration (transfer).
#   40 s, 1 s: frame_drop ECU_AccelCmd_2. As the corruption of 3, without crc_reject events.
#   50 s, 2 s: babbling_node: a rogue process sends ID 0x000 at 2000 frames/s (babbler_start/stop).
#              The hub has no arbitration and the nodes filter by ID, so the control loop does
#              not change: same trajectory as without it (the twin ignores it).
#   60 s, 2 s: node_bus_off ecu8 (bus_off/bus_on). Vehicle 8's commands are missing: hold, then
#              braking; 9 loses hop 1 (CACC3) and hop 2 of 8 ... no: 9 loses hop 1 from 8 -> CACC3;
#              ECU 8 reconnects with its old state and ramps from the applied acceleration.
#   70 s, 1 s: node_bus_off channel. No V2V is forwarded: every follower in ACC until 71.1 s.
# Expected: no collision.
name: faults-bus
seed: 1
dt: 0.1
duration: 80.0
platoon: {followers: 9, vehicle_length: 5.0}
leader: {profile: data/ngsim_i80_leader.csv}
# The paper's L = 5 m equals the 5 m vehicle length: a 0 m standstill gap, so any stop to
# standstill ends in contact. L = 7 m leaves a 2 m gap at standstill.
controller: {policy: dift, discretisation: exact, h_d: 1.0, L: 7.0}
channel:
  loss: {model: perfect}
faults:
  - {kind: frame_corrupt, message: ECU_AccelCmd_3, start: 10.0, duration: 2.0}
  - {kind: frame_corrupt, message: V2V_BSM_5, start: 20.0, duration: 2.0}
  - {kind: frame_drop, message: PLANT_Radar_7, start: 30.0, duration: 1.0}
  - {kind: frame_drop, message: ECU_AccelCmd_2, start: 40.0, duration: 1.0}
  - {kind: babbling_node, frame_id: 0x000, rate_hz: 2000, start: 50.0, duration: 2.0}
  - {kind: node_bus_off, node: ecu8, start: 60.0, duration: 2.0}
  - {kind: node_bus_off, node: channel, start: 70.0, duration: 1.0}
failsafe:
  plant: {hold_s: 0.3, decel: 2.0, jerk: 2.5}
  ecu: {sensor_timeout_s: 0.5, decel: 2.0, max_jerk: 2.5}
bus: {interface: hub}
timing: {mode: lockstep}
dbc: ../dbc/platoon.dbc
