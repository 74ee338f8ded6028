/*
 * Test harness (not firmware): reads "ID HEX" lines (hex id, hex data) from stdin and for each
 * prints one line: the E2E result, every raw signal as name=value, and the frame packed again
 * from those values; for CUT_TARGET it also prints TARGET lines from the assembler. The Python
 * test compares this with the Python codec, value for value and bit for bit.
 */
#include <stdio.h>
#include <string.h>

#include "ys3am.h"
#include "ys3am_e2e.h"

static void hex(const uint8_t *d, int n)
{
    for (int i = 0; i < n; i++) {
        printf("%02X", d[i]);
    }
}

int main(void)
{
    char line[256];
    struct ys3am_target_assembler as;
    ys3am_target_reset(&as);
    while (fgets(line, sizeof line, stdin) != NULL) {
        unsigned id;
        char data_hex[64];
        uint8_t d[8] = {0}, re[8] = {0};
        if (sscanf(line, "%x %63s", &id, data_hex) != 2) {
            printf("BADLINE\n");
            continue;
        }
        int n = (int)(strlen(data_hex) / 2);
        if (n > 8) {
            n = 8;
        }
        for (int i = 0; i < n; i++) {
            unsigned b;
            sscanf(data_hex + 2 * i, "%2x", &b);
            d[i] = (uint8_t)b;
        }
        printf("%03X %s", id, ys3am_e2e_check((uint16_t)id, d, (size_t)n) == 0 ? "ok" : "crc");
        int r = -1;
        switch (id) {
        case YS3AM_STOP_RESUME_FRAME_ID: {
            struct ys3am_stop_resume_t m;
            if (ys3am_stop_resume_unpack(&m, d, (size_t)n) == 0) {
                printf(" command=%u counter=%u crc=%u reason=%u", m.command, m.counter, m.crc, m.reason);
                r = ys3am_stop_resume_pack(re, &m, sizeof re);
            }
            break;
        }
        case YS3AM_CUT_TARGET_FRAME_ID: {
            struct ys3am_cut_target_t m;
            memset(&m, 0, sizeof m);
            if (ys3am_cut_target_unpack(&m, d, (size_t)n) == 0) {
                printf(" counter=%u crc=%u dry_run=%u part=%u target_id=%u", m.counter, m.crc, m.dry_run, m.part,
                       m.target_id);
                switch (m.part) {
                case 0: printf(" pos_x=%d pos_y=%d", m.pos_x, m.pos_y); break;
                case 1: printf(" confidence=%u pos_z=%d radius=%u", m.confidence, m.pos_z, m.radius); break;
                case 2: printf(" approach_az=%d approach_el=%d", m.approach_az, m.approach_el); break;
                case 3: printf(" length=%u valid_for=%u", m.length, m.valid_for); break;
                case 4: printf(" data_parts=%u payload_crc=%u", m.data_parts, m.payload_crc); break;
                default: break;
                }
                r = ys3am_cut_target_pack(re, &m, sizeof re);
            }
            break;
        }
        case YS3AM_TARGET_REPLY_FRAME_ID: {
            struct ys3am_target_reply_t m;
            if (ys3am_target_reply_unpack(&m, d, (size_t)n) == 0) {
                printf(" counter=%u crc=%u queue_depth=%u reason=%u result=%u target_id=%u", m.counter, m.crc,
                       m.queue_depth, m.reason, m.result, m.target_id);
                r = ys3am_target_reply_pack(re, &m, sizeof re);
            }
            break;
        }
        case YS3AM_CTRL_STATUS_FRAME_ID: {
            struct ys3am_ctrl_status_t m;
            if (ys3am_ctrl_status_unpack(&m, d, (size_t)n) == 0) {
                printf(" counter=%u crc=%u current_target=%u cuts_done=%u error_code=%u queue_depth=%u state=%u",
                       m.counter, m.crc, m.current_target, m.cuts_done, m.error_code, m.queue_depth, m.state);
                r = ys3am_ctrl_status_pack(re, &m, sizeof re);
            }
            break;
        }
        case YS3AM_HOST_HEARTBEAT_FRAME_ID: {
            struct ys3am_host_heartbeat_t m;
            if (ys3am_host_heartbeat_unpack(&m, d, (size_t)n) == 0) {
                printf(" counter=%u crc=%u host_state=%u uptime=%u", m.counter, m.crc, m.host_state, m.uptime);
                r = ys3am_host_heartbeat_pack(re, &m, sizeof re);
            }
            break;
        }
        default:
            break;
        }
        if (r > 0) {
            printf(" repacked=");
            hex(re, r);
        }
        printf("\n");
        if (id == YS3AM_CUT_TARGET_FRAME_ID && n == 8 && ys3am_e2e_check((uint16_t)id, d, 8) == 0) {
            struct ys3am_target t;
            int s = ys3am_target_feed(&as, d, &t);
            if (s == YS3AM_TARGET_COMPLETE) {
                printf("TARGET target_id=%u pos_x=%d pos_y=%d pos_z=%d radius=%u confidence=%u approach_az=%d "
                       "approach_el=%d length=%u valid_for=%u dry_run=%u\n", t.target_id, t.pos_x, t.pos_y, t.pos_z,
                       t.radius, t.confidence, t.approach_az, t.approach_el, t.length, t.valid_for, t.dry_run);
            } else if (s == YS3AM_TARGET_MALFORMED) {
                printf("TARGET malformed target_id=%u\n", as.rejected_id);
            }
        }
    }
    return 0;
}
