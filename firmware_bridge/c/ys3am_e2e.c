/* ys3am end-effector protocol: E2E protection and all-or-nothing target assembly (hand-written). */
#include "ys3am_e2e.h"

#include <string.h>

#include "ys3am.h"

uint8_t ys3am_crc8(const uint8_t *data, size_t len, uint8_t crc)
{
    for (size_t i = 0; i < len; i++) {
        crc ^= data[i];
        for (int b = 0; b < 8; b++) {
            crc = (uint8_t)((crc & 0x80u) ? ((unsigned)(crc << 1) ^ 0x1Du) : (unsigned)(crc << 1));
        }
    }
    return crc;
}

uint16_t ys3am_crc16(const uint8_t *data, size_t len, uint16_t crc)
{
    for (size_t i = 0; i < len; i++) {
        crc ^= (uint16_t)(data[i] << 8);
        for (int b = 0; b < 8; b++) {
            crc = (uint16_t)((crc & 0x8000u) ? ((unsigned)(crc << 1) ^ 0x1021u) : (unsigned)(crc << 1));
        }
    }
    return crc;
}

uint8_t ys3am_e2e_crc(uint16_t frame_id, const uint8_t *data, size_t len)
{
    uint8_t id[2] = {(uint8_t)(frame_id & 0xFFu), (uint8_t)(frame_id >> 8)};
    uint8_t crc = ys3am_crc8(id, 2, 0xFFu);
    if (len > 1) {
        crc = ys3am_crc8(data + 1, len - 1, crc);
    }
    return (uint8_t)(crc ^ 0xFFu);
}

int ys3am_e2e_check(uint16_t frame_id, const uint8_t *data, size_t len)
{
    return (len >= 2 && data[0] == ys3am_e2e_crc(frame_id, data, len)) ? 0 : -1;
}

void ys3am_e2e_seal(uint16_t frame_id, uint8_t *data, size_t len)
{
    data[0] = ys3am_e2e_crc(frame_id, data, len);
}

void ys3am_target_reset(struct ys3am_target_assembler *a)
{
    memset(a, 0, sizeof(*a));
}

static int broken(struct ys3am_target_assembler *a, uint16_t frame_target_id)
{
    uint16_t id = a->active ? a->target_id : frame_target_id;
    ys3am_target_reset(a);
    a->rejected_id = id;
    a->discarding = 1;
    a->discarding_id = id;
    return YS3AM_TARGET_MALFORMED;
}

int ys3am_target_feed(struct ys3am_target_assembler *a, const uint8_t data[8], struct ys3am_target *out)
{
    struct ys3am_cut_target_t m;
    memset(&m, 0, sizeof m);
    if (ys3am_cut_target_unpack(&m, data, 8) != 0 || m.part > 4) {
        return broken(a, m.target_id);
    }
    if (m.part == 0) { /* a new target always starts here, abandoning an unfinished one */
        ys3am_target_reset(a);
        a->active = 1;
        a->target_id = m.target_id;
        a->counter = m.counter;
        a->dry_run = m.dry_run;
        memcpy(a->frames[0], data, 8);
        a->parts = 1;
        return YS3AM_TARGET_PENDING;
    }
    if (!a->active && a->discarding && m.target_id == a->discarding_id) {
        return YS3AM_TARGET_PENDING; /* the rest of a transfer already answered malformed */
    }
    if (!a->active || m.target_id != a->target_id || m.counter != ((a->counter + 1u) & 0x0Fu)
        || m.dry_run != a->dry_run) {
        return broken(a, m.target_id);
    }
    a->counter = m.counter;
    if (m.part < 4) {
        if (m.part != a->parts) {
            return broken(a, m.target_id);
        }
        memcpy(a->frames[m.part], data, 8);
        a->parts++;
        return YS3AM_TARGET_PENDING;
    }
    /* commit */
    uint16_t crc = 0xFFFFu;
    for (int p = 0; p < 4; p++) {
        crc = ys3am_crc16(a->frames[p] + 2, 6, crc);
    }
    if (a->parts != 4 || m.data_parts != 4 || m.payload_crc != crc) {
        return broken(a, m.target_id);
    }
    struct ys3am_cut_target_t p0, p1, p2, p3;
    ys3am_cut_target_unpack(&p0, a->frames[0], 8);
    ys3am_cut_target_unpack(&p1, a->frames[1], 8);
    ys3am_cut_target_unpack(&p2, a->frames[2], 8);
    ys3am_cut_target_unpack(&p3, a->frames[3], 8);
    out->target_id = a->target_id;
    out->pos_x = p0.pos_x;
    out->pos_y = p0.pos_y;
    out->pos_z = p1.pos_z;
    out->radius = p1.radius;
    out->confidence = p1.confidence;
    out->approach_az = p2.approach_az;
    out->approach_el = p2.approach_el;
    out->length = p3.length;
    out->valid_for = p3.valid_for;
    out->dry_run = a->dry_run;
    ys3am_target_reset(a);
    return YS3AM_TARGET_COMPLETE;
}
