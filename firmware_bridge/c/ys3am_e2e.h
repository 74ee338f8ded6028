/*
 * ys3am end-effector protocol: what the DBC cannot describe (hand-written; see ../README.md).
 *
 * - End-to-end protection of every message: byte 0 = CRC-8/SAE-J1850 (poly 0x1D, init 0xFF,
 *   xorout 0xFF) over the 11-bit arbitration id as two bytes (little endian) followed by bytes
 *   1..DLC-1; the low nibble of byte 1 is an alive counter, +1 mod 16 per frame of one id.
 * - CUT_TARGET comes as parts 0..3 and a commit (part 4). Apply a target only when
 *   ys3am_target_feed() returns YS3AM_TARGET_COMPLETE.
 * - dry_run (byte 1, bit 7, the same in all five frames): a bench test. Check such a target as any
 *   other and answer TARGET_REPLY result 2 (dry_run), but never move the arm for it.
 */
#ifndef YS3AM_E2E_H
#define YS3AM_E2E_H

#include <stddef.h>
#include <stdint.h>

#define YS3AM_TARGET_PENDING 0
#define YS3AM_TARGET_COMPLETE 1
#define YS3AM_TARGET_MALFORMED (-1)

uint8_t ys3am_crc8(const uint8_t *data, size_t len, uint8_t crc);
uint16_t ys3am_crc16(const uint8_t *data, size_t len, uint16_t crc);

/* CRC-8 over id and data[1..len-1]: what byte 0 must hold. */
uint8_t ys3am_e2e_crc(uint16_t frame_id, const uint8_t *data, size_t len);
/* 0 when byte 0 matches, -1 otherwise. */
int ys3am_e2e_check(uint16_t frame_id, const uint8_t *data, size_t len);
/* Write byte 0 of a frame whose bytes 1.. are filled in. */
void ys3am_e2e_seal(uint16_t frame_id, uint8_t *data, size_t len);

/* A complete cut target, raw wire units (0.1 mm, mrad, 0.5 %, ms). */
struct ys3am_target {
    uint16_t target_id;
    int16_t pos_x, pos_y, pos_z;
    uint8_t radius, confidence;
    int16_t approach_az, approach_el;
    uint16_t length, valid_for;
    uint8_t dry_run; /* 1: never act on it (no motion, no cut); reply result dry_run */
};

struct ys3am_target_assembler {
    uint16_t rejected_id; /* after YS3AM_TARGET_MALFORMED: the target_id to put in the reply */
    int active;
    uint16_t target_id;
    uint16_t discarding_id; /* with discarding: the rest of a broken transfer, dropped unanswered */
    int discarding;
    uint8_t dry_run;
    uint8_t counter;
    uint8_t parts;
    uint8_t frames[4][8];
};

void ys3am_target_reset(struct ys3am_target_assembler *a);
/* Feed one E2E-checked CUT_TARGET frame (8 bytes). On YS3AM_TARGET_COMPLETE *out holds the target;
 * on YS3AM_TARGET_MALFORMED the half-built target was discarded: answer TARGET_REPLY rejected,
 * malformed, with target_id = a->rejected_id; the rest of that transfer (frames of that id up to
 * the next part 0) then returns YS3AM_TARGET_PENDING, unanswered, so one broken transfer is answered
 * once. Drop frames whose alive counter repeats the previous one before feeding them (CAN can
 * deliver a frame twice). */
int ys3am_target_feed(struct ys3am_target_assembler *a, const uint8_t data[8], struct ys3am_target *out);

#endif
