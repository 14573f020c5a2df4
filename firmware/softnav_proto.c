/* softnav link protocol v3: reference codec, parser and MACs (see softnav_proto.h, docs/protocol.md). */
#include "softnav_proto.h"

#include <string.h>

/* ------------------------------------------------------------------ CRC, bytes */

uint16_t sn_crc16(const uint8_t *data, size_t n, uint16_t crc)
{
    size_t i;
    int bit;
    for (i = 0; i < n; ++i) {
        crc ^= data[i];
        for (bit = 0; bit < 8; ++bit) {
            crc = (crc & 1u) ? (uint16_t)((crc >> 1) ^ 0xA001u) : (uint16_t)(crc >> 1);
        }
    }
    return crc;
}

uint16_t sn_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

uint32_t sn_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

int32_t sn_get_i32(const uint8_t *p)
{
    uint32_t u = sn_get_u32(p);
    /* two's complement without implementation-defined conversion */
    return (u & 0x80000000u) ? (int32_t)(-(int32_t)(~u) - 1) : (int32_t)u;
}

uint64_t sn_get_u64(const uint8_t *p) { return (uint64_t)sn_get_u32(p) | ((uint64_t)sn_get_u32(p + 4) << 32); }

void sn_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

void sn_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

void sn_put_i32(uint8_t *p, int32_t v) { sn_put_u32(p, (uint32_t)v); }

void sn_put_u64(uint8_t *p, uint64_t v)
{
    sn_put_u32(p, (uint32_t)(v & 0xFFFFFFFFu));
    sn_put_u32(p + 4, (uint32_t)(v >> 32));
}

/* ---------------------------------------------------------------------- frames */

size_t sn_encode_frame(const sn_frame_t *f, uint8_t *out, size_t cap)
{
    size_t total = SN_FRAME_OVERHEAD + (size_t)f->len;
    uint16_t crc;
    if (cap < total || (f->len && f->payload == NULL)) {
        return 0;
    }
    out[0] = SN_START_BYTE;
    out[1] = f->len;
    out[2] = f->addr;
    sn_put_u16(out + 3, f->session);
    sn_put_u32(out + 5, f->seq);
    out[9] = f->msg_id;
    if (f->len) {
        memmove(out + SN_HEADER_SIZE, f->payload, f->len);
    }
    memcpy(out + SN_HEADER_SIZE + f->len, f->tag, SN_TAG_SIZE);
    crc = sn_crc16(out + 1, SN_HEADER_SIZE - 1 + (size_t)f->len + SN_TAG_SIZE, 0xFFFFu);
    sn_put_u16(out + SN_HEADER_SIZE + SN_TAG_SIZE + f->len, crc);
    return total;
}

/* ------------------------------------------------------------- MACs (BLAKE2s) */

static const uint32_t blake2s_iv[8] = {0x6A09E667u, 0xBB67AE85u, 0x3C6EF372u, 0xA54FF53Au,
                                       0x510E527Fu, 0x9B05688Cu, 0x1F83D9ABu, 0x5BE0CD19u};

static const uint8_t blake2s_sigma[10][16] = {
    {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15}, {14, 10, 4, 8, 9, 15, 13, 6, 1, 12, 0, 2, 11, 7, 5, 3},
    {11, 8, 12, 0, 5, 2, 15, 13, 10, 14, 3, 6, 7, 1, 9, 4}, {7, 9, 3, 1, 13, 12, 11, 14, 2, 6, 5, 10, 4, 0, 15, 8},
    {9, 0, 5, 7, 2, 4, 10, 15, 14, 1, 11, 12, 6, 8, 3, 13}, {2, 12, 6, 10, 0, 11, 8, 3, 4, 13, 7, 5, 15, 14, 1, 9},
    {12, 5, 1, 15, 14, 13, 4, 10, 0, 7, 6, 3, 9, 2, 8, 11}, {13, 11, 7, 14, 12, 1, 3, 9, 5, 0, 15, 4, 8, 6, 2, 10},
    {6, 15, 14, 9, 11, 3, 0, 8, 12, 2, 13, 7, 1, 4, 10, 5}, {10, 2, 8, 4, 7, 6, 1, 5, 15, 11, 9, 14, 3, 12, 13, 0}};

static uint32_t rotr32(uint32_t x, unsigned n) { return (x >> n) | (x << (32u - n)); }

#define SN_G(a, b, c, d, x, y)                                                                                         \
    do {                                                                                                               \
        v[a] = v[a] + v[b] + (x);                                                                                      \
        v[d] = rotr32(v[d] ^ v[a], 16);                                                                                \
        v[c] = v[c] + v[d];                                                                                            \
        v[b] = rotr32(v[b] ^ v[c], 12);                                                                                \
        v[a] = v[a] + v[b] + (y);                                                                                      \
        v[d] = rotr32(v[d] ^ v[a], 8);                                                                                 \
        v[c] = v[c] + v[d];                                                                                            \
        v[b] = rotr32(v[b] ^ v[c], 7);                                                                                 \
    } while (0)

static void blake2s_compress(sn_blake2s_t *s, int last)
{
    uint32_t v[16], m[16];
    unsigned i;
    for (i = 0; i < 8; ++i) {
        v[i] = s->h[i];
        v[i + 8] = blake2s_iv[i];
    }
    v[12] ^= s->t[0];
    v[13] ^= s->t[1];
    if (last) v[14] = ~v[14];
    for (i = 0; i < 16; ++i) m[i] = sn_get_u32(s->b + 4u * i);
    for (i = 0; i < 10; ++i) {
        const uint8_t *z = blake2s_sigma[i];
        SN_G(0, 4, 8, 12, m[z[0]], m[z[1]]);
        SN_G(1, 5, 9, 13, m[z[2]], m[z[3]]);
        SN_G(2, 6, 10, 14, m[z[4]], m[z[5]]);
        SN_G(3, 7, 11, 15, m[z[6]], m[z[7]]);
        SN_G(0, 5, 10, 15, m[z[8]], m[z[9]]);
        SN_G(1, 6, 11, 12, m[z[10]], m[z[11]]);
        SN_G(2, 7, 8, 13, m[z[12]], m[z[13]]);
        SN_G(3, 4, 9, 14, m[z[14]], m[z[15]]);
    }
    for (i = 0; i < 8; ++i) s->h[i] ^= v[i] ^ v[i + 8];
}

int sn_blake2s_init(sn_blake2s_t *s, size_t outlen, const uint8_t *key, size_t keylen)
{
    unsigned i;
    if (outlen == 0 || outlen > 32 || keylen > 32 || (keylen && key == NULL)) return -1;
    for (i = 0; i < 8; ++i) s->h[i] = blake2s_iv[i];
    s->h[0] ^= 0x01010000u ^ ((uint32_t)keylen << 8) ^ (uint32_t)outlen;
    s->t[0] = s->t[1] = 0;
    s->c = 0;
    s->outlen = outlen;
    memset(s->b, 0, sizeof s->b);
    if (keylen) {
        sn_blake2s_update(s, key, keylen);
        s->c = 64; /* the key block is a full block */
    }
    return 0;
}

void sn_blake2s_update(sn_blake2s_t *s, const uint8_t *in, size_t n)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        if (s->c == 64) {
            s->t[0] += (uint32_t)s->c;
            if (s->t[0] < s->c) s->t[1]++;
            blake2s_compress(s, 0);
            s->c = 0;
        }
        s->b[s->c++] = in[i];
    }
}

void sn_blake2s_final(sn_blake2s_t *s, uint8_t *out)
{
    size_t i;
    s->t[0] += (uint32_t)s->c;
    if (s->t[0] < s->c) s->t[1]++;
    while (s->c < 64) s->b[s->c++] = 0;
    blake2s_compress(s, 1);
    for (i = 0; i < s->outlen; ++i) out[i] = (uint8_t)((s->h[i >> 2] >> (8u * (i & 3u))) & 0xFFu);
}

int sn_blake2s(uint8_t *out, size_t outlen, const uint8_t *key, size_t keylen, const uint8_t *in, size_t n)
{
    sn_blake2s_t s;
    if (sn_blake2s_init(&s, outlen, key, keylen) != 0) return -1;
    sn_blake2s_update(&s, in, n);
    sn_blake2s_final(&s, out);
    return 0;
}

void sn_session_key(uint8_t key[SN_KEY_SIZE], const uint8_t host_key[SN_HOST_KEY_SIZE], uint64_t device_nonce,
                    uint16_t session, uint32_t boot_id, uint8_t addr)
{
    uint8_t data[23];
    memcpy(data, "softnav3", 8);
    sn_put_u64(data + 8, device_nonce);
    sn_put_u16(data + 16, session);
    sn_put_u32(data + 18, boot_id);
    data[22] = addr;
    (void)sn_blake2s(key, SN_KEY_SIZE, host_key, SN_HOST_KEY_SIZE, data, sizeof data);
}

void sn_frame_tag(const sn_frame_t *f, const uint8_t key[SN_KEY_SIZE], uint8_t tag[SN_TAG_SIZE])
{
    sn_blake2s_t s;
    uint8_t head[SN_HEADER_SIZE - 1];
    head[0] = f->len;
    head[1] = f->addr;
    sn_put_u16(head + 2, f->session);
    sn_put_u32(head + 4, f->seq);
    head[8] = f->msg_id;
    (void)sn_blake2s_init(&s, SN_TAG_SIZE, key, SN_KEY_SIZE);
    sn_blake2s_update(&s, head, sizeof head);
    if (f->len) sn_blake2s_update(&s, f->payload, f->len);
    sn_blake2s_final(&s, tag);
}

void sn_frame_sign(sn_frame_t *f, const uint8_t *key)
{
    if (key == NULL) {
        memset(f->tag, 0, SN_TAG_SIZE);
    } else {
        sn_frame_tag(f, key, f->tag);
    }
}

int sn_frame_verify(const sn_frame_t *f, const uint8_t key[SN_KEY_SIZE])
{
    uint8_t want[SN_TAG_SIZE], diff = 0;
    unsigned i;
    sn_frame_tag(f, key, want);
    for (i = 0; i < SN_TAG_SIZE; ++i) diff = (uint8_t)(diff | (want[i] ^ f->tag[i]));
    return diff == 0;
}

void sn_parser_init(sn_parser_t *p, uint8_t max_payload)
{
    memset(p, 0, sizeof *p);
    p->max_payload = max_payload;
}

static void drop(sn_parser_t *p, uint16_t k)
{
    memmove(p->buf, p->buf + k, (size_t)(p->n - k));
    p->n = (uint16_t)(p->n - k);
}

/* Process the buffer: emit every frame it completes; stop when more bytes are needed. */
static void scan(sn_parser_t *p, sn_frame_cb cb, void *ctx)
{
    for (;;) {
        uint16_t start = 0, total;
        uint8_t length;
        while (start < p->n && p->buf[start] != SN_START_BYTE) {
            ++start;
        }
        if (start) {
            p->stats.garbage_bytes += start;
            drop(p, start);
        }
        if (p->n < 2) {
            return;
        }
        length = p->buf[1];
        if (length > p->max_payload) {
            p->stats.bad_length++;
            p->stats.garbage_bytes++;
            drop(p, 1);
            continue;
        }
        total = (uint16_t)(SN_FRAME_OVERHEAD + length);
        if (p->n < total) {
            return;
        }
        if (sn_crc16(p->buf + 1, (size_t)total - 3u, 0xFFFFu) != sn_get_u16(p->buf + total - 2)) {
            p->stats.bad_crc++;
            p->stats.garbage_bytes++;
            drop(p, 1);
            continue;
        }
        {
            sn_frame_t f;
            f.addr = p->buf[2];
            f.session = sn_get_u16(p->buf + 3);
            f.seq = sn_get_u32(p->buf + 5);
            f.msg_id = p->buf[9];
            f.len = length;
            f.payload = p->buf + SN_HEADER_SIZE;
            memcpy(f.tag, p->buf + SN_HEADER_SIZE + length, SN_TAG_SIZE);
            p->stats.frames++;
            if (cb) {
                cb(&f, ctx);
            }
        }
        drop(p, total);
    }
}

void sn_parser_feed(sn_parser_t *p, const uint8_t *data, size_t n, sn_frame_cb cb, void *ctx)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        /* after scan() the buffer holds less than one full candidate, so there is room */
        p->buf[p->n++] = data[i];
        scan(p, cb, ctx);
    }
}

void sn_parser_flush(sn_parser_t *p, sn_frame_cb cb, void *ctx)
{
    scan(p, cb, ctx);
    while (p->n) {
        p->stats.truncated++;
        p->stats.garbage_bytes++;
        drop(p, 1);
        scan(p, cb, ctx);
    }
}

/* -------------------------------------------------------------------- messages */

int sn_decode_message(uint8_t msg_id, const uint8_t *b, uint8_t len, sn_msg_t *m)
{
    uint8_t i, n;
    m->msg_id = msg_id;
    switch (msg_id) {
    case SN_ARM:
    case SN_VENT:
    case SN_HEARTBEAT:
    case SN_GET_STATE:
    case SN_GET_POSE:
    case SN_BYE:
    case SN_TARE:
        return len == 0 ? 0 : -1;
    case SN_HELLO:
        if (len != 5u + SN_HOST_KEY_SIZE) return -1;
        m->u.hello.version = b[0];
        m->u.hello.nonce = sn_get_u32(b + 1);
        memcpy(m->u.hello.host_key, b + 5, SN_HOST_KEY_SIZE);
        return 0;
    case SN_HELLO_REPLY:
        if (len != 33) return -1;
        m->u.hello_reply.version = b[0];
        m->u.hello_reply.kind = b[1];
        m->u.hello_reply.n_chambers = b[2];
        m->u.hello_reply.session = sn_get_u16(b + 3);
        m->u.hello_reply.boot_id = sn_get_u32(b + 5);
        m->u.hello_reply.nonce = sn_get_u32(b + 9);
        m->u.hello_reply.u_max_pa = sn_get_i32(b + 13);
        m->u.hello_reply.slew_pa_s = sn_get_u32(b + 17);
        m->u.hello_reply.watchdog_us = sn_get_u32(b + 21);
        m->u.hello_reply.device_nonce = sn_get_u64(b + 25);
        return 0;
    case SN_SET_PRESSURE:
        if (len % 4u != 0 || len < 4 || len > 4u * SN_MAX_CHAMBERS) return -1;
        n = (uint8_t)(len / 4u);
        m->u.set_pressure.n = n;
        for (i = 0; i < n; ++i) m->u.set_pressure.setpoint_pa[i] = sn_get_i32(b + 4u * i);
        return 0;
    case SN_STATE:
        if (len < 7) return -1;
        n = b[0];
        if (n < 1 || n > SN_MAX_CHAMBERS || len != 7u + 12u * n || b[1] > 1) return -1;
        m->u.state.n = n;
        m->u.state.armed = b[1];
        m->u.state.fault = b[2];
        m->u.state.boot_id = sn_get_u32(b + 3);
        for (i = 0; i < n; ++i) {
            m->u.state.measured_pa[i] = sn_get_i32(b + 7u + 4u * i);
            m->u.state.setpoint_pa[i] = sn_get_i32(b + 7u + 4u * (n + i));
            m->u.state.volume_nl[i] = sn_get_i32(b + 7u + 4u * (2u * n + i));
        }
        return 0;
    case SN_POSE:
        if (len != 32) return -1;
        m->u.pose.t_us = sn_get_u64(b);
        for (i = 0; i < 3; ++i) {
            m->u.pose.position_um[i] = sn_get_i32(b + 8u + 4u * i);
            m->u.pose.axis_q30[i] = sn_get_i32(b + 20u + 4u * i);
        }
        return 0;
    case SN_RESET_FAULT:
        if (len != 1) return -1;
        m->u.reset_fault.fault = b[0];
        return 0;
    case SN_ACK:
        if (len != 5) return -1;
        m->u.ack.msg_id = b[0];
        m->u.ack.boot_id = sn_get_u32(b + 1);
        return 0;
    case SN_ERROR:
        if (len != 6) return -1;
        m->u.error.code = b[0];
        m->u.error.msg_id = b[1];
        m->u.error.boot_id = sn_get_u32(b + 2);
        return 0;
    default:
        return -1;
    }
}

int sn_encode_message(const sn_msg_t *m, uint8_t *b)
{
    uint8_t i, n;
    switch (m->msg_id) {
    case SN_ARM:
    case SN_VENT:
    case SN_HEARTBEAT:
    case SN_GET_STATE:
    case SN_GET_POSE:
    case SN_BYE:
    case SN_TARE:
        return 0;
    case SN_HELLO:
        b[0] = m->u.hello.version;
        sn_put_u32(b + 1, m->u.hello.nonce);
        memcpy(b + 5, m->u.hello.host_key, SN_HOST_KEY_SIZE);
        return 5 + (int)SN_HOST_KEY_SIZE;
    case SN_HELLO_REPLY:
        b[0] = m->u.hello_reply.version;
        b[1] = m->u.hello_reply.kind;
        b[2] = m->u.hello_reply.n_chambers;
        sn_put_u16(b + 3, m->u.hello_reply.session);
        sn_put_u32(b + 5, m->u.hello_reply.boot_id);
        sn_put_u32(b + 9, m->u.hello_reply.nonce);
        sn_put_i32(b + 13, m->u.hello_reply.u_max_pa);
        sn_put_u32(b + 17, m->u.hello_reply.slew_pa_s);
        sn_put_u32(b + 21, m->u.hello_reply.watchdog_us);
        sn_put_u64(b + 25, m->u.hello_reply.device_nonce);
        return 33;
    case SN_SET_PRESSURE:
        n = m->u.set_pressure.n;
        if (n < 1 || n > SN_MAX_CHAMBERS) return -1;
        for (i = 0; i < n; ++i) sn_put_i32(b + 4u * i, m->u.set_pressure.setpoint_pa[i]);
        return 4 * n;
    case SN_STATE:
        n = m->u.state.n;
        if (n < 1 || n > SN_MAX_CHAMBERS || m->u.state.armed > 1) return -1;
        b[0] = n;
        b[1] = m->u.state.armed;
        b[2] = m->u.state.fault;
        sn_put_u32(b + 3, m->u.state.boot_id);
        for (i = 0; i < n; ++i) {
            sn_put_i32(b + 7u + 4u * i, m->u.state.measured_pa[i]);
            sn_put_i32(b + 7u + 4u * (n + i), m->u.state.setpoint_pa[i]);
            sn_put_i32(b + 7u + 4u * (2u * n + i), m->u.state.volume_nl[i]);
        }
        return 7 + 12 * n;
    case SN_POSE:
        sn_put_u64(b, m->u.pose.t_us);
        for (i = 0; i < 3; ++i) {
            sn_put_i32(b + 8u + 4u * i, m->u.pose.position_um[i]);
            sn_put_i32(b + 20u + 4u * i, m->u.pose.axis_q30[i]);
        }
        return 32;
    case SN_RESET_FAULT:
        b[0] = m->u.reset_fault.fault;
        return 1;
    case SN_ACK:
        b[0] = m->u.ack.msg_id;
        sn_put_u32(b + 1, m->u.ack.boot_id);
        return 5;
    case SN_ERROR:
        b[0] = m->u.error.code;
        b[1] = m->u.error.msg_id;
        sn_put_u32(b + 2, m->u.error.boot_id);
        return 6;
    default:
        return -1;
    }
}
