/*
 * rthcp_furuta.ino: the rthcp reference firmware on an Arduino-class board.
 *
 * UNTESTED: this sketch has never been compiled in the rthcp repository (it has no Arduino
 * toolchain) and never run on hardware. The protocol logic is firmware/rthcp_device.c/.h,
 * tested on a PC against the Python host. Arduino compiles only this folder: copy those two
 * files here before building (`make -C firmware arduino-sync`, or by hand; the copies are
 * not kept in git, so there is one core and it is the tested one). Only the hardware part below is new here: keep it thin, and
 * check pins, encoder directions and the motor's sign on the bench with the motor
 * disconnected before anything else.
 *
 * Assumed hardware (change the constants below to yours):
 *   - a board with at least four interrupt-capable pins: Teensy 3.x/4.x (every pin) or an
 *     Arduino Mega 2560 (pins 2, 3, 18, 19, 20, 21). An Uno has only two: not enough for
 *     two quadrature encoders decoded at 4 counts per line.
 *   - two quadrature encoders (A/B channels), 512 lines = 2048 counts per revolution on
 *     the Qube-class robot; the pendulum must hang still at power-on (its 0).
 *   - an H-bridge driven by PWM (magnitude) + DIR (sign), from a supply of SUPPLY_MV.
 *   - the host on the USB serial port (`/dev/ttyACM0` on Linux).
 *
 * Every tick (50 Hz, from micros()): read both encoders; the core chooses the output and
 * sends the State; drive the motor with that voltage until the next tick. Bytes from the
 * host are handed to the core as they arrive, so a Command takes effect at the next tick.
 */
#include "rthcp_device.h"

// ----------------------------------------------------------------------------------------
// Configuration: check every line against your wiring.
// ----------------------------------------------------------------------------------------
static const uint8_t ROTOR_A_PIN = 2;        // interrupt pins (Mega: 2, 3, 18, 19, 20, 21)
static const uint8_t ROTOR_B_PIN = 3;
static const uint8_t PENDULUM_A_PIN = 18;
static const uint8_t PENDULUM_B_PIN = 19;
static const uint8_t MOTOR_PWM_PIN = 9;      // H-bridge PWM input (a PWM-capable pin)
static const uint8_t MOTOR_DIR_PIN = 8;      // H-bridge direction input

static const uint32_t SUPPLY_MV = 12000;     // H-bridge supply: 100 % duty applies this
static const uint16_t MOTOR_MAX_MV = 10000;  // most the motor may get; a Config asking for
                                             // more is refused (Fault 2). <= SUPPLY_MV.
static const bool MOTOR_REVERSED = false;    // flip if a positive voltage turns the rotor
                                             // the wrong way (the host expects +V to drive
                                             // theta negative)
#define PWM_BITS 8                           // analogWrite resolution (AVR: 8 only)
static const uint32_t PWM_MAX = (1UL << PWM_BITS) - 1UL;
static const uint32_t PWM_FREQUENCY_HZ = 20000;  // Teensy only: above hearing. AVR boards
                                                 // keep their default (490 Hz on pin 9).

static const uint32_t TICK_US = 20000;       // 50 Hz: the protocol's tick
static const uint32_t BAUD = 115200;         // ignored by USB CDC; a UART needs >= 115200
static const uint8_t FIRMWARE_VERSION[3] = {0, 1, 0};
static const char FIRMWARE_NAME[] = "rthcp-arduino";   // at most 16 characters

#if !defined(TEENSYDUINO) && PWM_BITS != 8
#error "analogWrite on AVR boards has 8 bits: set PWM_BITS to 8"
#endif

// ----------------------------------------------------------------------------------------
// Encoders: 4 counts per line, decoded in pin-change interrupts.
// ----------------------------------------------------------------------------------------
struct Encoder {
  volatile int32_t counts;
  volatile uint8_t ab;                       // last (A << 1 | B)
};

static Encoder rotor_encoder = {0, 0};
static Encoder pendulum_encoder = {0, 0};

// Count change for (previous AB << 2 | current AB): +1 / -1 for a valid quadrature step,
// 0 for no change or an impossible double step (a missed edge: better lost than wrong).
static const int8_t QUADRATURE_STEP[16] = {0, -1, 1, 0, 1, 0, 0, -1,
                                           -1, 0, 0, 1, 0, 1, -1, 0};

static inline void encoder_update(Encoder &e, uint8_t pin_a, uint8_t pin_b) {
  uint8_t ab = (uint8_t)((digitalRead(pin_a) << 1) | digitalRead(pin_b));
  e.counts += QUADRATURE_STEP[(e.ab << 2) | ab];
  e.ab = ab;
}

static void rotor_isr() { encoder_update(rotor_encoder, ROTOR_A_PIN, ROTOR_B_PIN); }
static void pendulum_isr() { encoder_update(pendulum_encoder, PENDULUM_A_PIN, PENDULUM_B_PIN); }

// A 32-bit read is not atomic on an 8-bit CPU: copy both counters with interrupts off.
static void read_encoders(int32_t *rotor, int32_t *pendulum) {
  noInterrupts();
  *rotor = rotor_encoder.counts;
  *pendulum = pendulum_encoder.counts;
  interrupts();
}

// ----------------------------------------------------------------------------------------
// Motor: PWM magnitude + DIR sign.
// ----------------------------------------------------------------------------------------
static void drive_motor(int16_t voltage_mv) {
  int32_t mv = MOTOR_REVERSED ? -(int32_t)voltage_mv : (int32_t)voltage_mv;
  uint32_t magnitude = (uint32_t)(mv < 0 ? -mv : mv);
  uint32_t duty = (magnitude * PWM_MAX + SUPPLY_MV / 2) / SUPPLY_MV;   // rounded
  if (duty > PWM_MAX) {
    duty = PWM_MAX;
  }
  digitalWrite(MOTOR_DIR_PIN, mv < 0 ? HIGH : LOW);
  analogWrite(MOTOR_PWM_PIN, (int)duty);
}

// ----------------------------------------------------------------------------------------
// Time and bytes.
// ----------------------------------------------------------------------------------------
// micros() wraps every 71.6 minutes; the protocol's device time is 64-bit. Called on every
// pass of loop(), so no wrap is ever missed.
static uint64_t micros64() {
  static uint32_t last = 0;
  static uint32_t high = 0;
  uint32_t now = micros();
  if (now < last) {
    ++high;
  }
  last = now;
  return ((uint64_t)high << 32) | now;
}

static uint32_t dropped_bytes = 0;

// Never block the control loop on a host that is not reading (or not there): drop the
// frame, as a UART would. The host resynchronises and counts the missed ticks. On AVR
// boards the TX buffer is 64 bytes; a State is 29.
static void serial_write(void *ctx, const uint8_t *data, size_t len) {
  (void)ctx;
  if ((size_t)Serial.availableForWrite() < len) {
    dropped_bytes += len;
    return;
  }
  Serial.write(data, len);
}

static rthcp_device_t device;
static uint64_t next_tick_us = 0;

void setup() {
  pinMode(MOTOR_DIR_PIN, OUTPUT);
  pinMode(MOTOR_PWM_PIN, OUTPUT);
#if defined(TEENSYDUINO)
  analogWriteResolution(PWM_BITS);
  analogWriteFrequency(MOTOR_PWM_PIN, PWM_FREQUENCY_HZ);
#endif
  drive_motor(0);                            // 0 V before anything else

  // Pull-ups suit open-collector encoder outputs; use INPUT for push-pull ones.
  pinMode(ROTOR_A_PIN, INPUT_PULLUP);
  pinMode(ROTOR_B_PIN, INPUT_PULLUP);
  pinMode(PENDULUM_A_PIN, INPUT_PULLUP);
  pinMode(PENDULUM_B_PIN, INPUT_PULLUP);
  rotor_encoder.ab = (uint8_t)((digitalRead(ROTOR_A_PIN) << 1) | digitalRead(ROTOR_B_PIN));
  pendulum_encoder.ab =
      (uint8_t)((digitalRead(PENDULUM_A_PIN) << 1) | digitalRead(PENDULUM_B_PIN));
  attachInterrupt(digitalPinToInterrupt(ROTOR_A_PIN), rotor_isr, CHANGE);
  attachInterrupt(digitalPinToInterrupt(ROTOR_B_PIN), rotor_isr, CHANGE);
  attachInterrupt(digitalPinToInterrupt(PENDULUM_A_PIN), pendulum_isr, CHANGE);
  attachInterrupt(digitalPinToInterrupt(PENDULUM_B_PIN), pendulum_isr, CHANGE);

  Serial.begin(BAUD);

  rthcp_device_info_t info;
  info.protocol_version = RTHCP_PROTOCOL_VERSION;
  info.firmware_version[0] = FIRMWARE_VERSION[0];
  info.firmware_version[1] = FIRMWARE_VERSION[1];
  info.firmware_version[2] = FIRMWARE_VERSION[2];
  info.firmware_name = FIRMWARE_NAME;
  info.hardware_max_mv = (uint16_t)(MOTOR_MAX_MV < SUPPLY_MV ? MOTOR_MAX_MV : SUPPLY_MV);
  rthcp_device_init(&device, &info, serial_write, NULL);
  next_tick_us = micros64();
}

void loop() {
  // The host's bytes, as they come (the watchdog dates each Command by its arrival).
  uint8_t rx[32];
  size_t n = 0;
  while (n < sizeof rx && Serial.available() > 0) {
    rx[n++] = (uint8_t)Serial.read();
  }
  if (n > 0) {
    rthcp_device_receive(&device, rx, n, micros64());
  }

  uint64_t now_us = micros64();
  if (now_us < next_tick_us) {
    return;
  }
  // The tick, in the protocol's order: measure, let the core choose and send, drive.
  int32_t rotor, pendulum;
  read_encoders(&rotor, &pendulum);
  int16_t voltage_mv = rthcp_device_tick(&device, now_us, rotor, pendulum, NULL);
  drive_motor(voltage_mv);

  next_tick_us += TICK_US;
  if (now_us > next_tick_us + 5UL * TICK_US) {
    next_tick_us = now_us + TICK_US;         // far behind (a blocked loop): no burst of ticks
  }
}
