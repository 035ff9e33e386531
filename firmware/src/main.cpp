/*
 * up2speed car firmware - Arduino/NimBLE glue around the plain-C core in firmware/core.
 *
 * Everything that decides anything (frame checks, sequence window, watchdog, speed -> PWM,
 * angle -> servo pulse) is in the core and tested on the host; this file only moves bytes and
 * pin levels:
 *   NimBLE task:  onWrite / onConnect / onDisconnect -> one-slot mailbox + event flags
 *   loop():       mailbox -> up2s_car_on_frame, up2s_car_tick(millis()), outputs -> pins,
 *                 telemetry notify every UP2S_TELEMETRY_PERIOD_MS.
 * The core is only ever called from loop(), so it needs no locking of its own.
 */
#include <Arduino.h>
#include <NimBLEDevice.h>

#include "up2s_build_config.h"
#include "up2s_car.h"
#include "up2s_pins.h"

namespace {

constexpr char kServiceUuid[] = "6E400001-B5A3-F393-E0A9-E50E24DCCA9E"; // Nordic UART Service
constexpr char kRxUuid[] = "6E400002-B5A3-F393-E0A9-E50E24DCCA9E";      // host -> car commands
constexpr char kTxUuid[] = "6E400003-B5A3-F393-E0A9-E50E24DCCA9E";      // car -> host telemetry
constexpr size_t kMaxFrame = 20;                                         // ATT_MTU 23 - 3

up2s_car g_car;
bool g_config_ok = false;
NimBLECharacteristic *g_tx = nullptr;

// --- NimBLE task -> loop() handoff -------------------------------------------------------------
// One slot, newest frame wins (same policy as the host link); frames older than a disconnect
// are dropped with it. Link changes bump an epoch so loop() cannot miss a quick
// disconnect + reconnect between two iterations.
portMUX_TYPE g_mux = portMUX_INITIALIZER_UNLOCKED;
uint8_t g_rx[kMaxFrame];
size_t g_rx_len = 0;
bool g_rx_full = false;
bool g_link_up = false;
uint32_t g_link_epoch = 0;

class ServerCallbacks : public NimBLEServerCallbacks {
    void onConnect(NimBLEServer *server, NimBLEConnInfo &info) override
    {
        // 7.5-15 ms connection interval, no peripheral latency, 400 ms supervision timeout:
        // low command latency, and a vanished host is noticed well before the battery dies.
        server->updateConnParams(info.getConnHandle(), 6, 12, 0, 40);
        portENTER_CRITICAL(&g_mux);
        g_link_up = true;
        ++g_link_epoch;
        portEXIT_CRITICAL(&g_mux);
    }

    void onDisconnect(NimBLEServer *, NimBLEConnInfo &, int) override
    {
        portENTER_CRITICAL(&g_mux);
        g_link_up = false;
        ++g_link_epoch;
        g_rx_full = false;
        portEXIT_CRITICAL(&g_mux);
        NimBLEDevice::startAdvertising();
    }
};

class RxCallbacks : public NimBLECharacteristicCallbacks {
    void onWrite(NimBLECharacteristic *chr, NimBLEConnInfo &) override
    {
        NimBLEAttValue value = chr->getValue();
        // Oversized writes are clipped to kMaxFrame (!= UP2S_CMD_LEN), so the core rejects them
        // as UP2S_ERR_LENGTH without ever reading past the buffer.
        const size_t n = value.size() < kMaxFrame ? value.size() : kMaxFrame;
        portENTER_CRITICAL(&g_mux);
        memcpy(g_rx, value.data(), n);
        g_rx_len = n;
        g_rx_full = true;
        portEXIT_CRITICAL(&g_mux);
    }
};

ServerCallbacks g_server_callbacks;
RxCallbacks g_rx_callbacks;

// --- pins ------------------------------------------------------------------------------------------
#if ESP_ARDUINO_VERSION_MAJOR >= 3
void pwm_attach(uint8_t pin, uint8_t /*channel*/, uint32_t hz, uint8_t bits) { ledcAttach(pin, hz, bits); }
void pwm_write(uint8_t pin, uint8_t /*channel*/, uint32_t duty) { ledcWrite(pin, duty); }
#else
// Arduino-ESP32 2.x: channels 0 and 2 sit on different LEDC timers (timer = channel / 2), so the
// 20 kHz motor and the 50 Hz servo do not fight over one timer's frequency.
void pwm_attach(uint8_t pin, uint8_t channel, uint32_t hz, uint8_t bits)
{
    ledcSetup(channel, hz, bits);
    ledcAttachPin(pin, channel);
}
void pwm_write(uint8_t /*pin*/, uint8_t channel, uint32_t duty) { ledcWrite(channel, duty); }
#endif
constexpr uint8_t kMotorChannel = 0;
constexpr uint8_t kServoChannel = 2;

up2s_actuation g_applied;
bool g_applied_valid = false;

void apply_outputs()
{
    up2s_actuation out;
    up2s_car_get_outputs(&g_car, &out);
    if (g_applied_valid && memcmp(&out, &g_applied, sizeof out) == 0) {
        return;
    }
    if (!g_applied_valid || out.motor_mode != g_applied.motor_mode) {
        pwm_write(UP2S_PIN_PWMA, kMotorChannel, 0); // no drive while the H-bridge switches direction
    }
    digitalWrite(UP2S_PIN_AIN1, out.ain1 ? HIGH : LOW);
    digitalWrite(UP2S_PIN_AIN2, out.ain2 ? HIGH : LOW);
    pwm_write(UP2S_PIN_PWMA, kMotorChannel, out.motor_duty);
    pwm_write(UP2S_PIN_SERVO, kServoChannel, out.servo_duty);
    g_applied = out;
    g_applied_valid = true;
}

uint16_t battery_mv()
{
    const uint32_t mv = analogReadMilliVolts(UP2S_PIN_BATTERY_ADC) * UP2S_BATTERY_DIVIDER_NUM / UP2S_BATTERY_DIVIDER_DEN;
    return mv > 0xFFFFu ? 0xFFFFu : static_cast<uint16_t>(mv);
}

} // namespace

void setup()
{
    // Motor driver disabled (external pull-down already holds STBY low) until outputs are safe.
    pinMode(UP2S_PIN_STBY, OUTPUT);
    digitalWrite(UP2S_PIN_STBY, LOW);
    pinMode(UP2S_PIN_AIN1, OUTPUT);
    pinMode(UP2S_PIN_AIN2, OUTPUT);
    Serial.begin(115200);

    up2s_car_config cfg;
    up2s_car_config_default(&cfg, UP2S_CAR_ID);
    cfg.act.servo_trim_us = UP2S_SERVO_TRIM_US;
    cfg.act.servo_us_per_rad = UP2S_SERVO_US_PER_RAD;
    cfg.act.speed_full_scale_mm_s = UP2S_SPEED_FULL_SCALE_MM_S;
    cfg.act.motor_reversed = UP2S_MOTOR_REVERSED;
    cfg.act.servo_period_us = 1000000u / UP2S_SERVO_PWM_HZ;
    const up2s_config_result cfg_res = up2s_car_init(&g_car, &cfg, millis());
    g_config_ok = cfg_res == UP2S_CFG_OK;

    pwm_attach(UP2S_PIN_PWMA, kMotorChannel, UP2S_MOTOR_PWM_HZ, g_car.cfg.act.motor_pwm_bits);
    pwm_attach(UP2S_PIN_SERVO, kServoChannel, UP2S_SERVO_PWM_HZ, g_car.cfg.act.servo_pwm_bits);
    analogSetPinAttenuation(UP2S_PIN_BATTERY_ADC, ADC_11db);
    apply_outputs(); // brake + neutral steering
    digitalWrite(UP2S_PIN_STBY, HIGH); // short brake needs the driver enabled

    if (!g_config_ok) {
        // Bad calibration in platformio.ini: stay braked, do not advertise, say why.
        for (;;) {
            Serial.printf("up2s car %u: invalid calibration (up2s_config_result %d); braked\n",
                          static_cast<unsigned>(UP2S_CAR_ID), static_cast<int>(cfg_res));
            delay(1000);
        }
    }

    char name[24];
    snprintf(name, sizeof name, "up2s-car-%u", static_cast<unsigned>(UP2S_CAR_ID));
    NimBLEDevice::init(name);
    NimBLEServer *server = NimBLEDevice::createServer();
    server->setCallbacks(&g_server_callbacks);
    NimBLEService *svc = server->createService(kServiceUuid);
    NimBLECharacteristic *rx =
        svc->createCharacteristic(kRxUuid, NIMBLE_PROPERTY::WRITE | NIMBLE_PROPERTY::WRITE_NR, kMaxFrame);
    rx->setCallbacks(&g_rx_callbacks);
    g_tx = svc->createCharacteristic(kTxUuid, NIMBLE_PROPERTY::NOTIFY, UP2S_TELEM_LEN);
    svc->start();
    NimBLEAdvertising *adv = NimBLEDevice::getAdvertising();
    adv->setName(name);
    adv->addServiceUUID(kServiceUuid);
    adv->enableScanResponse(true);
    adv->start();
    Serial.printf("%s advertising\n", name);
}

void loop()
{
    static uint32_t next_telemetry_ms = 0;
    static uint32_t seen_epoch = 0;
    uint8_t frame[kMaxFrame];
    size_t frame_len = 0;
    bool have_frame, link_up;
    uint32_t epoch;

    portENTER_CRITICAL(&g_mux);
    have_frame = g_rx_full;
    if (have_frame) {
        memcpy(frame, g_rx, g_rx_len);
        frame_len = g_rx_len;
        g_rx_full = false;
    }
    link_up = g_link_up;
    epoch = g_link_epoch;
    portEXIT_CRITICAL(&g_mux);

    const uint32_t now = millis();
    if (epoch != seen_epoch) {
        // Any link change passes through "disconnected" (brake, sequence window reset) and
        // ends in the link's current state.
        seen_epoch = epoch;
        up2s_car_status st;
        up2s_car_get_status(&g_car, &st);
        if (st.state != UP2S_STATE_DISCONNECTED) {
            up2s_car_on_disconnect(&g_car, now);
        }
        if (link_up) {
            up2s_car_on_connect(&g_car, now);
        }
    }
    if (have_frame) {
        up2s_car_on_frame(&g_car, frame, frame_len, now);
    }
    up2s_car_tick(&g_car, now);
    apply_outputs();

    if (g_tx != nullptr && link_up &&
        static_cast<int32_t>(now - next_telemetry_ms) >= 0) {
        uint8_t telem[UP2S_TELEM_LEN];
        const size_t n = up2s_car_telemetry(&g_car, battery_mv(), telem, sizeof telem);
        g_tx->setValue(telem, n);
        g_tx->notify();
        next_telemetry_ms = now + UP2S_TELEMETRY_PERIOD_MS;
    }
    delay(1); // ~1 kHz loop; yields to the idle task (task watchdog) and the NimBLE host
}
