// Reference firmware for the SPR steering MCU (Teensy 4.1 + Roboclaw Solo + absolute encoder).
// Implements the protocol documented in robot/drivers/steering_mcu.py:
//   frame = 0xAA 0x55 | type | seq | len | payload | CRC-16/CCITT-FALSE over type..payload (big-endian)
//   host->MCU 0x01 SET_PWM  int16 pwm*32767, uint8 flags (bit0 e-stop, latched until cleared)
//   host->MCU 0x02 PING
//   MCU->host 0x81 STATUS   uint32 micros, uint16 raw encoder, int16 applied pwm*32767, uint8 faults
// The position loop runs on the host (robot/lowlevel.py); this sketch only applies PWM, reads the encoder,
// enforces a 100 ms command timeout and reports faults at 250 Hz.
#include <Arduino.h>
#include <RoboClaw.h>   // BasicMicro Arduino library
#include <SPI.h>

static const uint8_t SYNC0 = 0xAA, SYNC1 = 0x55;
static const uint8_t T_SET_PWM = 0x01, T_PING = 0x02, T_STATUS = 0x81;
static const uint8_t F_ENCODER = 0x01, F_DRIVER = 0x02, F_HOST_TIMEOUT = 0x04, F_ESTOP = 0x08, F_LIMIT = 0x10;
static const uint32_t HOST_TIMEOUT_US = 100000, STATUS_PERIOD_US = 4000;
static const uint8_t ROBOCLAW_ADDR = 0x80;
static const int ENC_CS = 10;          // absolute encoder (SPI, 12-bit)
static const uint16_t ENC_LIMIT_LO = 1650, ENC_LIMIT_HI = 2446;  // +-35 deg about 2048

RoboClaw roboclaw(&Serial2, 10000);
int16_t applied = 0;
uint8_t faults = 0;
bool estop = false;
uint32_t last_cmd_us = 0, last_status_us = 0;
uint8_t seq_out = 0;

uint16_t crc16_ccitt_false(const uint8_t *d, size_t n) {
  uint16_t crc = 0xFFFF;
  for (size_t i = 0; i < n; ++i) {
    crc ^= (uint16_t)d[i] << 8;
    for (int b = 0; b < 8; ++b) crc = (crc & 0x8000) ? (crc << 1) ^ 0x1021 : (crc << 1);
  }
  return crc;
}

bool read_encoder(uint16_t &raw) {
  SPI.beginTransaction(SPISettings(1000000, MSBFIRST, SPI_MODE1));
  digitalWrite(ENC_CS, LOW);
  uint16_t v = SPI.transfer16(0xFFFF);
  digitalWrite(ENC_CS, HIGH);
  SPI.endTransaction();
  if (v == 0xFFFF) return false;  // no device / magnet error
  raw = (v >> 4) & 0x0FFF;
  return true;
}

void apply_pwm(int16_t pwm) {
  // Roboclaw duty is -32767..32767 in DutyM1.
  if (!roboclaw.DutyM1(ROBOCLAW_ADDR, pwm)) faults |= F_DRIVER; else faults &= ~F_DRIVER;
  applied = pwm;
}

void send_status() {
  uint16_t raw = 0;
  if (read_encoder(raw)) faults &= ~F_ENCODER; else faults |= F_ENCODER;
  if (raw < ENC_LIMIT_LO || raw > ENC_LIMIT_HI) faults |= F_LIMIT; else faults &= ~F_LIMIT;
  uint8_t f[5 + 9 + 2];
  f[0] = SYNC0; f[1] = SYNC1; f[2] = T_STATUS; f[3] = seq_out++; f[4] = 9;
  uint32_t t = micros();
  f[5] = t >> 24; f[6] = t >> 16; f[7] = t >> 8; f[8] = t;
  f[9] = raw >> 8; f[10] = raw;
  f[11] = (uint16_t)applied >> 8; f[12] = applied;
  f[13] = faults;
  uint16_t c = crc16_ccitt_false(f + 2, 3 + 9);
  f[14] = c >> 8; f[15] = c;
  Serial.write(f, sizeof f);
}

void handle(uint8_t type, const uint8_t *p, uint8_t n) {
  if (type == T_SET_PWM && n == 3) {
    int16_t pwm = (int16_t)((p[0] << 8) | p[1]);
    bool e = p[2] & 0x01;
    estop = e;  // latched while the host keeps the bit set; cleared by a frame without it
    if (estop) { faults |= F_ESTOP; pwm = 0; } else faults &= ~F_ESTOP;
    if (faults & F_LIMIT) {  // never drive further into an end stop
      uint16_t raw; read_encoder(raw);
      if ((raw > 2048 && pwm > 0) || (raw < 2048 && pwm < 0)) pwm = 0;
    }
    apply_pwm(pwm);
    last_cmd_us = micros();
    faults &= ~F_HOST_TIMEOUT;
  } else if (type == T_PING) {
    send_status();
  }
}

void setup() {
  Serial.begin(115200);
  Serial2.begin(38400);
  roboclaw.begin(38400);
  SPI.begin();
  pinMode(ENC_CS, OUTPUT); digitalWrite(ENC_CS, HIGH);
  apply_pwm(0);
}

void loop() {
  static uint8_t buf[5 + 64 + 2];
  static size_t have = 0;
  while (Serial.available()) {
    uint8_t b = Serial.read();
    if (have == 0 && b != SYNC0) continue;
    if (have == 1 && b != SYNC1) { have = 0; continue; }
    buf[have++] = b;
    if (have >= 5) {
      uint8_t n = buf[4];
      if (n > 64) { have = 0; continue; }
      if (have == (size_t)(5 + n + 2)) {
        uint16_t c = ((uint16_t)buf[5 + n] << 8) | buf[6 + n];
        if (c == crc16_ccitt_false(buf + 2, 3 + n)) handle(buf[2], buf + 5, n);
        have = 0;
      }
    }
  }
  uint32_t now = micros();
  if (now - last_cmd_us > HOST_TIMEOUT_US) { faults |= F_HOST_TIMEOUT; if (applied) apply_pwm(0); }
  if (now - last_status_us >= STATUS_PERIOD_US) { last_status_us = now; send_status(); }
}
