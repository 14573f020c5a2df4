/*
 * Test harness of the reference codec: hex in on stdin, hex and integers out on stdout.
 * Used by tests/firmware/test_c_codec.py to cross-test the C codec against the Python one.
 *
 *   M <max_payload>   re-initialise the parser with this payload bound
 *   K <key hex>       the session key (16 bytes) the frames' MACs are computed under (default zeros)
 *   P <hex>           feed bytes; per frame found:
 *                       F <addr> <session> <seq> <msg_id> <payload hex|-> <tag> <mac> <ok> D <fields...>
 *                       F <addr> <session> <seq> <msg_id> <payload hex|-> <tag> <mac> <ok> X  (no decode)
 *                         (tag: the frame's; mac: its tag under the key; ok: sn_frame_verify)
 *                       R <frame hex>  (the decoded message encoded again, D frames only)
 *   H <host key hex> <device nonce> <session> <boot id> <addr>   H <session key hex>
 *   B <outlen> <key hex|-> <data hex|->                         B <BLAKE2s digest hex>
 *   X                 flush (idle gap): same output for the frames it releases
 *   S                 S <frames> <garbage_bytes> <bad_length> <bad_crc> <truncated>
 *   G <seed> <count>  count random valid frames: G <frame hex> <msg_id> <fields...>
 *   Q                 quit
 * Fields are the payload's integers in wire order (docs/protocol.md), in decimal.
 *
 * Build: gcc -std=c99 -O2 -o harness harness.c softnav_proto.c
 */
#include "softnav_proto.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static sn_parser_t parser;
static uint8_t mac_key[SN_KEY_SIZE];

static void print_hex(const uint8_t *b, size_t n)
{
    size_t i;
    if (n == 0) {
        putchar('-');
        return;
    }
    for (i = 0; i < n; ++i) printf("%02x", b[i]);
}

static void print_fields(const sn_msg_t *m)
{
    unsigned i;
    switch (m->msg_id) {
    case SN_HELLO:
        printf(" %u %lu", m->u.hello.version, (unsigned long)m->u.hello.nonce);
        for (i = 0; i < SN_HOST_KEY_SIZE; ++i) printf(" %u", m->u.hello.host_key[i]);
        break;
    case SN_HELLO_REPLY: {
        const sn_hello_reply_t *h = &m->u.hello_reply;
        printf(" %u %u %u %u %lu %lu %ld %lu %lu %llu", h->version, h->kind, h->n_chambers, h->session,
               (unsigned long)h->boot_id, (unsigned long)h->nonce, (long)h->u_max_pa, (unsigned long)h->slew_pa_s,
               (unsigned long)h->watchdog_us, (unsigned long long)h->device_nonce);
        break;
    }
    case SN_SET_PRESSURE:
        for (i = 0; i < m->u.set_pressure.n; ++i) printf(" %ld", (long)m->u.set_pressure.setpoint_pa[i]);
        break;
    case SN_STATE: {
        const sn_state_t *s = &m->u.state;
        printf(" %u %u %u %lu", s->n, s->armed, s->fault, (unsigned long)s->boot_id);
        for (i = 0; i < s->n; ++i) printf(" %ld", (long)s->measured_pa[i]);
        for (i = 0; i < s->n; ++i) printf(" %ld", (long)s->setpoint_pa[i]);
        for (i = 0; i < s->n; ++i) printf(" %ld", (long)s->volume_nl[i]);
        break;
    }
    case SN_POSE:
        printf(" %llu", (unsigned long long)m->u.pose.t_us);
        for (i = 0; i < 3; ++i) printf(" %ld", (long)m->u.pose.position_um[i]);
        for (i = 0; i < 3; ++i) printf(" %ld", (long)m->u.pose.axis_q30[i]);
        break;
    case SN_RESET_FAULT:
        printf(" %u", m->u.reset_fault.fault);
        break;
    case SN_ACK:
        printf(" %u %lu", m->u.ack.msg_id, (unsigned long)m->u.ack.boot_id);
        break;
    case SN_ERROR:
        printf(" %u %u %lu", m->u.error.code, m->u.error.msg_id, (unsigned long)m->u.error.boot_id);
        break;
    default:
        break;
    }
}

static void on_frame(const sn_frame_t *f, void *ctx)
{
    sn_msg_t m;
    (void)ctx;
    uint8_t mac[SN_TAG_SIZE];
    printf("F %u %u %lu %u ", f->addr, f->session, (unsigned long)f->seq, f->msg_id);
    print_hex(f->payload, f->len);
    putchar(' ');
    print_hex(f->tag, SN_TAG_SIZE);
    putchar(' ');
    sn_frame_tag(f, mac_key, mac);
    print_hex(mac, SN_TAG_SIZE);
    printf(" %d", sn_frame_verify(f, mac_key));
    if (sn_decode_message(f->msg_id, f->payload, f->len, &m) == 0) {
        uint8_t payload[SN_MAX_PAYLOAD], out[SN_MAX_FRAME];
        sn_frame_t g = *f;
        int len = sn_encode_message(&m, payload);
        size_t n;
        fputs(" D", stdout);
        print_fields(&m);
        putchar('\n');
        g.len = (uint8_t)(len < 0 ? 0 : len);
        g.payload = payload;
        n = len < 0 ? 0 : sn_encode_frame(&g, out, sizeof out);
        fputs("R ", stdout);
        print_hex(out, n);
        putchar('\n');
    } else {
        fputs(" X\n", stdout);
    }
}

static int hexval(int c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* hex digits into out (at most cap bytes); returns the number of bytes */
static size_t read_hex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    int hi, lo;
    while (n < cap && s[0] && s[1] && (hi = hexval(s[0])) >= 0 && (lo = hexval(s[1])) >= 0) {
        out[n++] = (uint8_t)(hi * 16 + lo);
        s += 2;
    }
    return n;
}

/* xorshift64*: the random messages of G */
static uint64_t rng_state;
static uint32_t rnd(void)
{
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return (uint32_t)((rng_state * UINT64_C(2685821657736338717)) >> 32);
}

static void generate(uint64_t seed, long count)
{
    static const uint8_t ids[] = {SN_HELLO, SN_ARM, SN_VENT, SN_SET_PRESSURE, SN_HEARTBEAT, SN_GET_STATE, SN_GET_POSE,
                                  SN_RESET_FAULT, SN_BYE, SN_TARE, SN_ACK, SN_HELLO_REPLY, SN_STATE, SN_POSE, SN_ERROR};
    long k;
    unsigned i;
    rng_state = seed ? seed : 1;
    for (k = 0; k < count; ++k) {
        sn_msg_t m;
        uint8_t payload[SN_MAX_PAYLOAD], out[SN_MAX_FRAME];
        sn_frame_t f;
        int len;
        size_t n;
        memset(&m, 0, sizeof m);
        m.msg_id = ids[rnd() % (sizeof ids)];
        switch (m.msg_id) {
        case SN_HELLO:
            m.u.hello.version = (uint8_t)rnd();
            m.u.hello.nonce = rnd();
            for (i = 0; i < SN_HOST_KEY_SIZE; ++i) m.u.hello.host_key[i] = (uint8_t)rnd();
            break;
        case SN_HELLO_REPLY:
            m.u.hello_reply.version = (uint8_t)rnd();
            m.u.hello_reply.kind = (uint8_t)rnd();
            m.u.hello_reply.n_chambers = (uint8_t)rnd();
            m.u.hello_reply.session = (uint16_t)rnd();
            m.u.hello_reply.boot_id = rnd();
            m.u.hello_reply.nonce = rnd();
            m.u.hello_reply.u_max_pa = (int32_t)(rnd() & 0x7FFFFFFFu) - (int32_t)(rnd() & 0x3FFFFFFFu);
            m.u.hello_reply.slew_pa_s = rnd();
            m.u.hello_reply.watchdog_us = rnd();
            m.u.hello_reply.device_nonce = ((uint64_t)rnd() << 32) | rnd();
            break;
        case SN_SET_PRESSURE:
            m.u.set_pressure.n = (uint8_t)(1 + rnd() % SN_MAX_CHAMBERS);
            for (i = 0; i < m.u.set_pressure.n; ++i) m.u.set_pressure.setpoint_pa[i] = (int32_t)(rnd() % 400000u) - 100000;
            break;
        case SN_STATE:
            m.u.state.n = (uint8_t)(1 + rnd() % SN_MAX_CHAMBERS);
            m.u.state.armed = (uint8_t)(rnd() & 1u);
            m.u.state.fault = (uint8_t)(rnd() % 6u);
            m.u.state.boot_id = rnd();
            for (i = 0; i < m.u.state.n; ++i) {
                m.u.state.measured_pa[i] = (rnd() % 50u == 0) ? SN_INVALID_I32 : (int32_t)(rnd() % 200000u) - 1000;
                m.u.state.setpoint_pa[i] = (int32_t)(rnd() % 100000u);
                m.u.state.volume_nl[i] = (int32_t)(rnd() % 2000000u);
            }
            break;
        case SN_POSE:
            /* the host keeps t_s in f64 seconds: the round trip is exact to the us below 2^48 us (8.9 years) */
            m.u.pose.t_us = (rnd() % 50u == 0) ? SN_INVALID_U64 : ((((uint64_t)rnd() << 32) | rnd()) & ((UINT64_C(1) << 48) - 1));
            for (i = 0; i < 3; ++i) {
                m.u.pose.position_um[i] = (int32_t)(rnd() % 600000u) - 300000;
                m.u.pose.axis_q30[i] = (int32_t)(rnd() % 0x80000001u) - 0x40000000;
            }
            break;
        case SN_RESET_FAULT:
            m.u.reset_fault.fault = (uint8_t)rnd();
            break;
        case SN_ACK:
            m.u.ack.msg_id = (uint8_t)rnd();
            m.u.ack.boot_id = rnd();
            break;
        case SN_ERROR:
            m.u.error.code = (uint8_t)rnd();
            m.u.error.msg_id = (uint8_t)rnd();
            m.u.error.boot_id = rnd();
            break;
        default:
            break;
        }
        len = sn_encode_message(&m, payload);
        f.addr = (uint8_t)rnd();
        f.session = (uint16_t)rnd();
        f.seq = rnd();
        f.msg_id = m.msg_id;
        f.len = (uint8_t)len;
        f.payload = payload;
        for (i = 0; i < SN_TAG_SIZE; ++i) f.tag[i] = (uint8_t)rnd();
        n = sn_encode_frame(&f, out, sizeof out);
        fputs("G ", stdout);
        print_hex(out, n);
        printf(" %u", m.msg_id);
        print_fields(&m);
        putchar('\n');
    }
}

static uint8_t bytes[1 << 19];

int main(void)
{
    static char line[1 << 20];
    sn_parser_init(&parser, SN_MAX_PAYLOAD);
    while (fgets(line, sizeof line, stdin)) {
        char cmd = line[0];
        if (cmd == 'P') {
            size_t n = 0, i = 2;
            int hi, lo;
            while (line[i] && line[i + 1] && (hi = hexval(line[i])) >= 0 && (lo = hexval(line[i + 1])) >= 0) {
                bytes[n++] = (uint8_t)(hi * 16 + lo);
                i += 2;
            }
            sn_parser_feed(&parser, bytes, n, on_frame, NULL);
        } else if (cmd == 'X') {
            sn_parser_flush(&parser, on_frame, NULL);
        } else if (cmd == 'K') {
            read_hex(line + 2, mac_key, sizeof mac_key);
        } else if (cmd == 'H') {
            uint8_t host_key[SN_HOST_KEY_SIZE], key[SN_KEY_SIZE];
            unsigned long long nonce = 0;
            unsigned session = 0, addr = 0;
            unsigned long boot = 0;
            char hexkey[2 * SN_HOST_KEY_SIZE + 1];
            if (sscanf(line + 2, "%32s %llu %u %lu %u", hexkey, &nonce, &session, &boot, &addr) == 5) {
                read_hex(hexkey, host_key, sizeof host_key);
                sn_session_key(key, host_key, (uint64_t)nonce, (uint16_t)session, (uint32_t)boot, (uint8_t)addr);
                fputs("H ", stdout);
                print_hex(key, sizeof key);
                putchar('\n');
            }
        } else if (cmd == 'B') {
            static char keyhex[80], datahex[1 << 19];
            uint8_t key[32], digest[32];
            unsigned outlen = 0;
            size_t keylen, n;
            if (sscanf(line + 2, "%u %79s %524287s", &outlen, keyhex, datahex) == 3) {
                keylen = keyhex[0] == '-' ? 0 : read_hex(keyhex, key, sizeof key);
                n = datahex[0] == '-' ? 0 : read_hex(datahex, bytes, sizeof bytes);
                if (sn_blake2s(digest, outlen, key, keylen, bytes, n) == 0) {
                    fputs("B ", stdout);
                    print_hex(digest, outlen);
                    putchar('\n');
                }
            }
        } else if (cmd == 'M') {
            sn_parser_init(&parser, (uint8_t)atoi(line + 2));
        } else if (cmd == 'S') {
            printf("S %lu %lu %lu %lu %lu\n", (unsigned long)parser.stats.frames,
                   (unsigned long)parser.stats.garbage_bytes, (unsigned long)parser.stats.bad_length,
                   (unsigned long)parser.stats.bad_crc, (unsigned long)parser.stats.truncated);
        } else if (cmd == 'G') {
            unsigned long long seed = 0;
            long count = 0;
            if (sscanf(line + 2, "%llu %ld", &seed, &count) == 2) generate((uint64_t)seed, count);
        } else if (cmd == 'Q') {
            break;
        }
        printf(".\n"); /* end of the reply to this command */
        fflush(stdout);
    }
    return 0;
}
