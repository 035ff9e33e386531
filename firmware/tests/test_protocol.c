/* Host tests of up2s_protocol against the shared vectors in firmware/test_vectors.json. */
#include <string.h>

#include "check.h"
#include "up2s_protocol.h"
#include "up2s_test_vectors.h"

static void test_crc(void)
{
    for (size_t i = 0; i < VEC_COUNT(VEC_CRC); ++i) {
        const char *s = VEC_CRC[i].ascii;
        CHECK_EQ_V(s, up2s_crc16((const uint8_t *)s, strlen(s)), VEC_CRC[i].crc);
    }
}

static void test_valid_commands(void)
{
    for (size_t i = 0; i < VEC_COUNT(VEC_CMD_VALID); ++i) {
        const vec_cmd *v = &VEC_CMD_VALID[i];
        up2s_command c;
        memset(&c, 0xA5, sizeof c);
        CHECK_EQ_V(v->name, up2s_decode_command(v->bytes, v->len, &c), UP2S_OK);
        CHECK_EQ_V(v->name, c.car_id, v->car_id);
        CHECK_EQ_V(v->name, c.seq, v->seq);
        CHECK_EQ_V(v->name, c.speed_mm_s, v->speed_mm_s);
        CHECK_EQ_V(v->name, c.steer_mrad, v->steer_mrad);
        CHECK_EQ_V(v->name, c.stop, v->stop);

        uint8_t buf[UP2S_CMD_LEN];
        CHECK_EQ_V(v->name, up2s_encode_command(&c, buf, sizeof buf), UP2S_CMD_LEN);
        CHECK_EQ_V(v->name, memcmp(buf, v->bytes, UP2S_CMD_LEN), 0);
        CHECK_EQ_V(v->name, up2s_encode_command(&c, buf, UP2S_CMD_LEN - 1u), 0);
    }
}

static void test_invalid_commands(void)
{
    for (size_t i = 0; i < VEC_COUNT(VEC_CMD_INVALID); ++i) {
        const vec_bad *v = &VEC_CMD_INVALID[i];
        up2s_command c = {9, 9, 9, 9, false};
        CHECK_EQ_V(v->name, up2s_decode_command(v->bytes, v->len, &c), v->error);
        CHECK_EQ_V(v->name, c.seq, 9); /* untouched on error */
    }
    up2s_command c;
    CHECK_EQ(up2s_decode_command(NULL, UP2S_CMD_LEN, &c), UP2S_ERR_LENGTH);
}

/* CRC-16 detects every single-bit error: flip each bit of each valid frame. */
static void test_single_bit_flips_rejected(void)
{
    for (size_t i = 0; i < VEC_COUNT(VEC_CMD_VALID); ++i) {
        const vec_cmd *v = &VEC_CMD_VALID[i];
        for (size_t bit = 0; bit < 8u * UP2S_CMD_LEN; ++bit) {
            uint8_t buf[UP2S_CMD_LEN];
            memcpy(buf, v->bytes, sizeof buf);
            buf[bit / 8u] = (uint8_t)(buf[bit / 8u] ^ (1u << (bit % 8u)));
            up2s_command c;
            CHECK_EQ_V(v->name, up2s_decode_command(buf, sizeof buf, &c), UP2S_ERR_CRC);
        }
    }
}

static void test_encode_rejects_out_of_range(void)
{
    for (size_t i = 0; i < VEC_COUNT(VEC_ENCODE_INVALID); ++i) {
        const vec_enc_bad *v = &VEC_ENCODE_INVALID[i];
        up2s_command c = {1, 0, v->speed_mm_s, v->steer_mrad, false};
        uint8_t buf[UP2S_CMD_LEN];
        CHECK_EQ_V(v->name, up2s_encode_command(&c, buf, sizeof buf), 0);
    }
}

static void test_seq(void)
{
    for (size_t i = 0; i < VEC_COUNT(VEC_SEQ); ++i) {
        CHECK_EQ_V("seq", up2s_seq_check(VEC_SEQ[i].last, VEC_SEQ[i].next), VEC_SEQ[i].result);
    }
    /* Property over a grid of `last` values: accepted iff 1..32767 ahead modulo 2^16. */
    const uint16_t lasts[] = {0u, 1u, 12345u, 32767u, 32768u, 65534u, 65535u};
    for (size_t j = 0; j < sizeof lasts / sizeof lasts[0]; ++j) {
        for (uint32_t ahead = 0; ahead < 65536u; ahead += 7u) {
            const uint16_t next = (uint16_t)(lasts[j] + ahead);
            const up2s_result want =
                ahead == 0u ? UP2S_ERR_SEQ_REPLAY : (ahead < 32768u ? UP2S_OK : UP2S_ERR_SEQ_STALE);
            if (up2s_seq_check(lasts[j], next) != want) {
                CHECK_EQ(up2s_seq_check(lasts[j], next), want);
            }
        }
    }
}

static void test_telemetry(void)
{
    for (size_t i = 0; i < VEC_COUNT(VEC_TELEM_VALID); ++i) {
        const vec_telem *v = &VEC_TELEM_VALID[i];
        up2s_telemetry t = {v->car_id, v->state, v->battery_mv, v->last_seq, v->watchdog_trips, v->rejected_frames};
        uint8_t buf[UP2S_TELEM_LEN];
        CHECK_EQ_V(v->name, up2s_encode_telemetry(&t, buf, sizeof buf), UP2S_TELEM_LEN);
        CHECK_EQ_V(v->name, v->len, UP2S_TELEM_LEN);
        CHECK_EQ_V(v->name, memcmp(buf, v->bytes, UP2S_TELEM_LEN), 0);
        up2s_telemetry d;
        CHECK_EQ_V(v->name, up2s_decode_telemetry(v->bytes, v->len, &d), UP2S_OK);
        CHECK_EQ_V(v->name, d.battery_mv, v->battery_mv);
        CHECK_EQ_V(v->name, d.last_seq, v->last_seq);
        CHECK_EQ_V(v->name, d.watchdog_trips, v->watchdog_trips);
        CHECK_EQ_V(v->name, d.rejected_frames, v->rejected_frames);
        CHECK_EQ_V(v->name, d.state, v->state);
        CHECK_EQ_V(v->name, d.car_id, v->car_id);
    }
    for (size_t i = 0; i < VEC_COUNT(VEC_TELEM_INVALID); ++i) {
        const vec_bad *v = &VEC_TELEM_INVALID[i];
        up2s_telemetry d;
        CHECK_EQ_V(v->name, up2s_decode_telemetry(v->bytes, v->len, &d), v->error);
    }
}

int main(void)
{
    test_crc();
    test_valid_commands();
    test_invalid_commands();
    test_single_bit_flips_rejected();
    test_encode_rejects_out_of_range();
    test_seq();
    test_telemetry();
    return check_report("test_protocol");
}
