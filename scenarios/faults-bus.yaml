# Bus and frame faults on the NGSIM run (docs/faults.md), lockstep. Frame faults act at the
# sender: the frame goes out altered, or not at all. The channel has no loss of its own (perfect).
#   10 s, 2 s: frame_corrupt ECU_AccelCmd_3. ECU 3 flips 1 bit of every command, the E2E CRC
#              fails: the plant rejects each one (crc_reject, PLANT_CmdMonitor.RejectedCmds),
#              holds vehicle 3's last acceleration for 0.3 s (command_missing), then ramps it at
#              2.5 m/s^3 to -2 m/s^2 (fallback_decel). ECU 3 sees (PLANT_Ego_3.Accel) that its
#              commands are not applied and ramps from the applied value (transfer_on at 10.4 s).
#              At 12 s the commands pass again (command_restored with -1.75 m/s^2, no jump).
#   20 s, 2 s: frame_corrupt V2V_BSM_5. The channel forwards the bad frames; ECU 6 rejects them
#              on hop 1 and ECU 7 on hop 2 (v2v_rejected, ECU_Status.RejectedFrames = 1): 6 goes
#              CACC1 -> CACC3, 7 CACC1 -> CACC2, at 20.1 s and back at 22.1 s.
#   30 s, 1 s: frame_drop PLANT_Radar_7. ECU 7 dead-reckons the range for 0.5 s (radar_hold_on),
#              then goes to FAULT (30.5 s) and ramps to -2 m/s^2; when the radar returns (31 s)
#              it leaves FAULT and ramps from the applied acceleration (transfer_on/off).
#   40 s, 1 s: frame_drop ECU_AccelCmd_2. As the corruption at 10 s, without crc_reject events.
#   50 s, 2 s: babbling_node: a rogue process sends ID 0x000 at 2000 frames/s (babbler_start,
#              babbler_stop). The hub has no arbitration and the nodes filter by ID, so the
#              control loop does not change. In lockstep the 20 steps take about 0.1 s of wall
#              time, so only about 230 frames go out (bus.log); the twin ignores this fault.
#   60 s, 2 s: node_bus_off ecu8 (bus_off, bus_on). ECU 8 is off the bus: vehicle 8's command is
#              missing (hold, then braking), its mode is NONE, vehicle 9 loses hop 1 (CACC3).
#              ECU 8 reconnects with its controller state (what it had received is dropped),
#              comes back in ACC (no V2V of the last step) and ramps from the applied acceleration.
#   70 s, 1 s: node_bus_off channel. No V2V is forwarded: every follower in ACC from 70.1 s to
#              71.0 s.
# Expected: no collision (min gap 6.8 m, vehicle 9).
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
