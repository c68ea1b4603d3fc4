--[[
rov_reboot_guard.lua: bluerov-companion's reboot guard, a Lua script that runs inside ArduSub.

What it does. While the companion flies, it sets SERVOn_FUNCTION of each motor output n to
RCIN(8 + m), m being the motor on that output (RC passthrough: 59..66 for Motor1..8 = 33..40),
and restores Motor m on release. ArduSub stores every PARAM_SET, so if it reboots in passthrough
it boots with the outputs still following RC channels 9-16 that nobody drives: the pilot's
joystick flies nothing. This script puts Motor m back on every output 1..8 it finds at RCIN(8 + m):
  * at its first run after boot, at once (ArduSub always boots disarmed, and nothing can have
    claimed the outputs yet: the companion engages only on a fresh GUIDED selection while armed);
  * later, once the vehicle has stayed disarmed with an output in passthrough for DISARMED_HOLD_MS
    (a companion that died or lost its link and never restored). The companion itself restores
    within a second of a disarm, so this only finishes what it could not.
It never acts while armed: handing the motors back to ArduSub's mixer while armed (in GUIDED
it flies to its own target) is the companion's decision (its release checks the mode), and
while disarmed the motors give no thrust whatever their function, so a restore moves nothing.

It acts only on a set the companion writes: FRAME_CONFIG 2 (VECTORED_6DOF, the BlueROV2 Heavy) and
every one of SERVO1..8 either Motor1..8 or RCIN9..16, with each motor on one output once mapped
back. Anything else (another frame, lights on an output) is left alone and said once.

Needs: ArduSub built with scripting, 4.5 or later (the API it uses is ArduPilot 4.3+; run on
4.7 SITL only), on a Navigator or an H7 board (not on 1 MB boards such as the Pixhawk 1);
SCR_ENABLE = 1 and a reboot (ArduSub's default is 0; scripting starts only at boot); this file
in the scripts folder: APM/scripts/ on the SD card, the scripts/ folder of ArduSub's working
directory on a Linux board (BlueOS with a Navigator), in SITL the scripts/ folder where ArduSub
runs (run.sh: $RUNDIR/$I/scripts).
It adds the parameter RGUARD_ENABLE (table key 46, default 1; 0 turns the guard off); the
companion's preflight looks for it to know the guard is running (docs/reboot.md).
]]

local TABLE_KEY = 46          -- parameter table key (0..200): unique among this autopilot's scripts
local MOTOR_BASE = 32         -- SERVOn_FUNCTION Motor m = 32 + m (33..40)
local RCIN_BASE = 50          -- SERVOn_FUNCTION RCIN c = 50 + c; motor m is driven on channel 8 + m
local N_OUTPUTS = 8
local FRAME_VECTORED_6DOF = 2
local PERIOD_MS = 500
local DISARMED_HOLD_MS = 5000
local SEV_WARNING, SEV_INFO = 4, 6

assert(param:add_table(TABLE_KEY, "RGUARD_", 1), "rov reboot guard: parameter table key 46 is taken")
assert(param:add_param(TABLE_KEY, 1, "ENABLE", 1), "rov reboot guard: cannot add RGUARD_ENABLE")
local ENABLE = Parameter("RGUARD_ENABLE")

local first_run = true
local disarmed_ms = 0         -- how long the vehicle has been disarmed with an output in passthrough
local last_refusal = nil      -- said once, until it changes

-- The outputs to give back {servo = motor}, their number, or nil and why the set is not ours.
local function plan()
  if param:get("FRAME_CONFIG") ~= FRAME_VECTORED_6DOF then
    return nil, 0, "FRAME_CONFIG is not 2 (VECTORED_6DOF)"
  end
  local todo, count, seen = {}, 0, {}
  for s = 1, N_OUTPUTS do
    local value = param:get(string.format("SERVO%d_FUNCTION", s))
    if value == nil then
      return nil, 0, string.format("SERVO%d_FUNCTION not found", s)
    end
    local fn = math.floor(value + 0.5)
    local motor
    if fn > MOTOR_BASE and fn <= MOTOR_BASE + N_OUTPUTS then
      motor = fn - MOTOR_BASE
    elseif fn > RCIN_BASE + 8 and fn <= RCIN_BASE + 8 + N_OUTPUTS then
      motor = fn - RCIN_BASE - 8
      todo[s] = motor
      count = count + 1
    else
      return nil, 0, string.format("SERVO%d_FUNCTION = %d is neither Motor1..8 nor RCIN9..16", s, fn)
    end
    if seen[motor] then
      return nil, 0, string.format("Motor%d would be on SERVO%d and SERVO%d", motor, seen[motor], s)
    end
    seen[motor] = s
  end
  return todo, count, nil
end

-- Motor m back on each output in `todo`, saved; `why` ends the message (STATUSTEXT: 50 characters).
local function restore(todo, why)
  local done, failed = "", ""
  for s = 1, N_OUTPUTS do
    local motor = todo[s]
    if motor ~= nil then
      local name = string.format("SERVO%d_FUNCTION", s)
      param:set_and_save(name, MOTOR_BASE + motor)
      if param:get(name) == MOTOR_BASE + motor then
        done = done .. tostring(s)
      else
        failed = failed .. tostring(s)
      end
    end
  end
  if failed ~= "" then
    gcs:send_text(SEV_WARNING, "RGUARD: could not restore SERVO " .. failed)
  end
  if done ~= "" then
    gcs:send_text(SEV_WARNING, string.format("RGUARD: Motor on SERVO %s %s", done, why))
  end
end

local function update()
  if ENABLE:get() ~= 1 then
    first_run, disarmed_ms = false, 0
    return update, PERIOD_MS
  end
  local todo, count, refusal = plan()
  if refusal ~= nil then
    if refusal ~= last_refusal then
      gcs:send_text(SEV_INFO, "RGUARD: idle: " .. refusal)
      last_refusal = refusal
    end
    first_run, disarmed_ms = false, 0
    return update, PERIOD_MS
  end
  last_refusal = nil
  if arming:is_armed() or count == 0 then
    disarmed_ms = 0
  elseif first_run then
    restore(todo, string.format("at boot +%s ms", tostring(millis())))
  else
    disarmed_ms = disarmed_ms + PERIOD_MS
    if disarmed_ms >= DISARMED_HOLD_MS then
      restore(todo, string.format("disarmed %d s", DISARMED_HOLD_MS // 1000))
      disarmed_ms = 0
    end
  end
  first_run = false
  return update, PERIOD_MS
end

gcs:send_text(SEV_INFO, "RGUARD: reboot guard running")
return update()
