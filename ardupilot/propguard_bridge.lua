-- propguard_bridge.lua: lets the PropGuard daemon (a companion computer) fly
-- the motors of an ArduCopter quadrotor.
--
-- ArduPilot handles no SET_ACTUATOR_CONTROL_TARGET and refuses
-- MAV_CMD_DO_SET_SERVO on motor outputs, so this script on the autopilot
-- takes the daemon's motor commands off the MAVLink link and writes them to
-- the motor outputs with SRV_Channels:set_output_pwm_chan_timeout. While it
-- writes, the mixer's own writes to those outputs are ignored; when the
-- daemon stops sending, the override runs out after PGB_TIMEOUT_MS and
-- ArduPilot's mixer has the motors back.
--
-- Install: copy into the autopilot's scripts folder (SITL: ./scripts in its
-- working directory), set SCR_ENABLE=1 and reboot. See docs/ardupilot.md.
--
-- Wire contract (the daemon side follows it):
--   message  SET_ACTUATOR_CONTROL_TARGET (139), MAVLink 2 (1 accepted too)
--   sender   system PGB_SYSID (0 = this vehicle's MAV_SYSID), component
--            PGB_COMPID (191, MAV_COMP_ID_ONBOARD_COMPUTER)
--   target_system = this vehicle's MAV_SYSID, target_component = 1 (autopilot)
--   group_mlx = 0
--   controls[0..3] = PWM in microseconds (as float) for Motor1..Motor4
--            (SERVOn_FUNCTION 33..36), controls[4..7] ignored
--   time_usec = vehicle time (recorded, not checked)
-- A message is applied only whole: all four values finite and within
-- [PWM_MIN, PWM_MAX] µs, else it is ignored and counted. Messages are
-- also ignored (and counted) while the vehicle is disarmed.
--
-- Status: "PropGuard bridge: override on 1500/1500/1500/1500" (the first
-- PWM values) once when an override starts, "PropGuard bridge: override
-- lapsed" once when it runs out (STATUSTEXT, severity WARNING). Once a second
-- while messages arrive it sends NAMED_VALUE_FLOAT PGB_OK (messages
-- applied) and PGB_REJ (messages rejected), both counted since boot.
--
-- Parameters (added by this script, table key 191, prefix PGB_):
--   PGB_TIMEOUT_MS  override lifetime after the last valid message (100 ms)
--   PGB_SYSID       accepted sender system id (0 = this vehicle's MAV_SYSID)
--   PGB_COMPID      accepted sender component id (191)

local PARAM_TABLE_KEY = 191
local DEFAULT_TIMEOUT_MS = 100
local DEFAULT_COMPID = 191
local PWM_MIN = 800
local PWM_MAX = 2200
local NUM_MOTORS = 4
local MOTOR1_FUNCTION = 33             -- SERVOn_FUNCTION of Motor1; Motor4 is 36
local MSG_ID = 139                     -- SET_ACTUATOR_CONTROL_TARGET
local CRC_EXTRA = 168
local PAYLOAD_LEN = 43                 -- time_usec u64, controls f32[8], group_mlx, target sys, comp
local QUEUE_DEPTH = 10
local MAX_PER_UPDATE = QUEUE_DEPTH     -- drain the whole queue each run
local PERIOD_MS = 1                    -- reschedule: keep the added latency ~1 ms
local REPORT_MS = 1000
local MAV_SEVERITY_WARNING = 4
local MAV_SEVERITY_INFO = 6

-- Parameters (fall back to the constants if the table cannot be added,
-- e.g. the key is taken by another script).
local p_timeout, p_sysid, p_compid
if param:add_table(PARAM_TABLE_KEY, "PGB_", 3) then
  param:add_param(PARAM_TABLE_KEY, 1, "TIMEOUT_MS", DEFAULT_TIMEOUT_MS)
  param:add_param(PARAM_TABLE_KEY, 2, "SYSID", 0)
  param:add_param(PARAM_TABLE_KEY, 3, "COMPID", DEFAULT_COMPID)
  p_timeout = Parameter("PGB_TIMEOUT_MS")
  p_sysid = Parameter("PGB_SYSID")
  p_compid = Parameter("PGB_COMPID")
else
  gcs:send_text(MAV_SEVERITY_WARNING, "PropGuard bridge: no PGB_ params, defaults used")
end

local function timeout_ms()
  local t = p_timeout and p_timeout:get() or DEFAULT_TIMEOUT_MS
  if t < 1 then t = 1 elseif t > 60000 then t = 60000 end
  return math.floor(t)
end

local function own_sysid()
  return math.floor(param:get("MAV_SYSID") or 1)
end

local function sender_sysid()
  local s = p_sysid and p_sysid:get() or 0
  if s == 0 then return own_sysid() end
  return math.floor(s)
end

local function sender_compid()
  return math.floor(p_compid and p_compid:get() or DEFAULT_COMPID)
end

mavlink:init(QUEUE_DEPTH, 1)   -- raises an error itself on failure
mavlink:register_rx_msgid(MSG_ID)

-- X.25 CRC (MAVLink's), over a string.
local function crc_x25(s, crc)
  for i = 1, #s do
    local tmp = string.byte(s, i) ~ (crc & 0xFF)
    tmp = (tmp ~ (tmp << 4)) & 0xFF
    crc = ((crc >> 8) ~ (tmp << 8) ~ (tmp << 3) ~ (tmp >> 4)) & 0xFFFF
  end
  return crc
end

-- Motor outputs, found once (SERVOn_FUNCTION does not change in flight;
-- looked up again while any is missing).
local motor_chan = {}
local function find_motors()
  local all = true
  for i = 1, NUM_MOTORS do
    if motor_chan[i] == nil then
      motor_chan[i] = SRV_Channels:find_channel(MOTOR1_FUNCTION + i - 1)
      if motor_chan[i] == nil then all = false end
    end
  end
  return all
end

local count_ok, count_rej = 0, 0
local rejects = {}                     -- reason -> count
local function reject(reason)
  count_rej = count_rej + 1
  rejects[reason] = (rejects[reason] or 0) + 1
  return nil
end

-- The bytes arrive as ArduPilot's mavlink_message_t: checksum u16, magic,
-- len, incompat_flags, compat_flags, seq, sysid, compid, msgid u24 (12
-- bytes), then the payload. Messages that failed ArduPilot's CRC check
-- are handed to scripts too, so the CRC is checked here. A MAVLink 2
-- sender drops trailing zero bytes of the payload; those bytes are taken
-- as zero here (ArduPilot zero-fills them too, but only up to the
-- length it knows).
-- Returns the four PWM values, or nil (counted) if the message is not one
-- to obey.
local function decode(msg)
  if #msg < 12 then return reject("short") end
  local checksum, magic, len, _, _, _, sysid, compid, msgid = string.unpack("<I2BBBBBBBI3", msg, 1)
  if msgid ~= MSG_ID then return reject("msgid") end
  if len > PAYLOAD_LEN or #msg < 12 + len then return reject("length") end
  local crc_input
  if magic == 0xFD then
    crc_input = string.sub(msg, 4, 12 + len)
  elseif magic == 0xFE then
    -- MAVLink 1 puts len, seq, sysid, compid, msgid (1 byte) on the wire
    crc_input = string.sub(msg, 4, 4) .. string.sub(msg, 7, 9) .. string.char(msgid & 0xFF)
      .. string.sub(msg, 13, 12 + len)
  else
    return reject("magic")
  end
  if crc_x25(crc_input .. string.char(CRC_EXTRA), 0xFFFF) ~= checksum then return reject("crc") end
  if sysid ~= sender_sysid() or compid ~= sender_compid() then return reject("sender") end
  local payload = string.sub(msg, 13, 12 + len) .. string.rep("\0", PAYLOAD_LEN - len)
  local _, c1, c2, c3, c4, _, _, _, _, group, tsys, tcomp = string.unpack("<I8ffffffffBBB", payload)
  if tsys ~= own_sysid() or tcomp ~= 1 then return reject("target") end
  -- never spin the motors of a disarmed vehicle (an override already
  -- running still ends by itself within PGB_TIMEOUT_MS)
  if not arming:is_armed() then return reject("disarmed") end
  if group ~= 0 then return reject("group") end
  local pwm = { c1, c2, c3, c4 }
  for i = 1, NUM_MOTORS do
    local v = pwm[i]
    -- v ~= v: NaN; the range test also rejects +-inf
    if v ~= v or v < PWM_MIN or v > PWM_MAX then return reject("value") end
    pwm[i] = math.floor(v + 0.5)
  end
  return pwm
end

local active = false
local last_ok_ms = 0
local last_report_ms = 0
local last_reported_ok, last_reported_rej = -1, -1

local function update()
  local now = millis():toint()
  local newest = nil
  for _ = 1, MAX_PER_UPDATE do
    local msg = mavlink:receive_chan()
    if msg == nil then break end
    local pwm = decode(msg)
    if pwm then
      count_ok = count_ok + 1
      newest = pwm
    end
  end

  if newest then
    if find_motors() then
      local t = timeout_ms()
      for i = 1, NUM_MOTORS do
        SRV_Channels:set_output_pwm_chan_timeout(motor_chan[i], newest[i], t)
      end
      last_ok_ms = now
      if not active then
        active = true
        -- STATUSTEXT carries 50 characters: this is 49 at most
        gcs:send_text(MAV_SEVERITY_WARNING, string.format("PropGuard bridge: override on %d/%d/%d/%d",
          newest[1], newest[2], newest[3], newest[4]))
      end
    else
      count_ok = count_ok - 1
      reject("no motor outputs")
    end
  elseif active and now - last_ok_ms > timeout_ms() then
    active = false
    gcs:send_text(MAV_SEVERITY_WARNING, "PropGuard bridge: override lapsed")
  end

  if now - last_report_ms >= REPORT_MS and (count_ok ~= last_reported_ok or count_rej ~= last_reported_rej) then
    last_report_ms = now
    last_reported_ok, last_reported_rej = count_ok, count_rej
    gcs:send_named_float("PGB_OK", count_ok)
    gcs:send_named_float("PGB_REJ", count_rej)
  end
  return update, PERIOD_MS
end

gcs:send_text(MAV_SEVERITY_INFO, string.format("PropGuard bridge: from %d/%d, timeout %d ms",
  sender_sysid(), sender_compid(), timeout_ms()))
return update()
