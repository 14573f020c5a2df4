/*
 * libFuzzer harness of the frame parser and the message codec.
 *
 * The first input byte picks the parser's payload bound, the second the chunk size; the rest
 * is the byte stream. Checked on every input: the parser never holds more than one candidate
 * frame, every frame it returns is byte for byte a correct encoding (CRC included), and every
 * payload that decodes encodes back to itself. AddressSanitizer/UBSan catch memory errors.
 *
 * Build and run (clang with libFuzzer), e.g. for 60 s:
 *   clang -std=c99 -g -O1 -fsanitize=fuzzer,address,undefined -o fuzz_parser fuzz_parser.c softnav_proto.c
 *   ./fuzz_parser -max_total_time=60 -max_len=4096
 * tests/firmware/test_c_codec.py runs it for a few seconds when clang supports -fsanitize=fuzzer.
 */
#include "softnav_proto.h"

#include <stdlib.h>
#include <string.h>

static void check_frame(const sn_frame_t *f, void *ctx)
{
    const sn_parser_t *p = (const sn_parser_t *)ctx;
    uint8_t out[SN_MAX_FRAME], payload[SN_MAX_PAYLOAD];
    sn_msg_t m;
    size_t n;
    if (f->len > p->max_payload) abort();
    n = sn_encode_frame(f, out, sizeof out);
    if (n != SN_FRAME_OVERHEAD + (size_t)f->len) abort();
    /* the bytes the parser accepted (still in its buffer) are exactly a correct encoding, CRC included */
    if (f->payload != p->buf + SN_HEADER_SIZE || memcmp(out, p->buf, n) != 0) abort();
    if (sn_decode_message(f->msg_id, f->payload, f->len, &m) == 0) {
        int len = sn_encode_message(&m, payload);
        if (len != (int)f->len || (len && memcmp(payload, f->payload, (size_t)len) != 0)) abort();
    }
    {
        /* a frame signed under any key verifies under it, and no longer once a tag byte changes */
        static const uint8_t key[SN_KEY_SIZE] = {1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16};
        sn_frame_t g = *f;
        sn_frame_sign(&g, key);
        if (!sn_frame_verify(&g, key)) abort();
        g.tag[f->len % SN_TAG_SIZE] ^= 0x01u;
        if (sn_frame_verify(&g, key)) abort();
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    sn_parser_t p;
    size_t chunk, i;
    if (size < 2) return 0;
    sn_parser_init(&p, data[0]);
    chunk = 1u + data[1] % 64u;
    data += 2;
    size -= 2;
    for (i = 0; i < size; i += chunk) {
        size_t n = size - i < chunk ? size - i : chunk;
        sn_parser_feed(&p, data + i, n, check_frame, &p);
        if (p.n >= SN_FRAME_OVERHEAD + (size_t)p.max_payload) abort();
    }
    sn_parser_flush(&p, check_frame, &p);
    if (p.n != 0) abort();
    return 0;
}

#ifdef SN_FUZZ_MAIN
/*
 * Without libFuzzer (e.g. gcc): the same checks on inputs from a fixed-seed generator -
 * valid frames, bit flips, truncations, stray start bytes and noise, in random chunks.
 *   gcc -std=c99 -O1 -g -fsanitize=address,undefined -DSN_FUZZ_MAIN -o fuzz_main fuzz_parser.c softnav_proto.c
 *   ./fuzz_main 200000
 */
#include <stdio.h>

static uint64_t s_rng = 0x9E3779B97F4A7C15u;
static uint32_t next_u32(void)
{
    s_rng ^= s_rng << 13;
    s_rng ^= s_rng >> 7;
    s_rng ^= s_rng << 17;
    return (uint32_t)(s_rng >> 16);
}

int main(int argc, char **argv)
{
    static uint8_t input[4096];
    long runs = argc > 1 ? atol(argv[1]) : 100000, r;
    for (r = 0; r < runs; ++r) {
        size_t n = 2;
        input[0] = (uint8_t)(next_u32() % 2u ? 255u : next_u32());
        input[1] = (uint8_t)next_u32();
        while (n < sizeof input - SN_MAX_FRAME && next_u32() % 16u) {
            uint32_t how = next_u32() % 8u;
            if (how < 4) { /* a valid frame, maybe damaged */
                uint8_t payload[SN_MAX_PAYLOAD];
                sn_frame_t f;
                size_t len, i;
                f.addr = (uint8_t)next_u32();
                f.session = (uint16_t)next_u32();
                f.seq = next_u32();
                f.msg_id = (uint8_t)next_u32();
                f.len = (uint8_t)(next_u32() % 2u ? next_u32() % 48u : next_u32());
                for (i = 0; i < f.len; ++i) payload[i] = (uint8_t)next_u32();
                for (i = 0; i < SN_TAG_SIZE; ++i) f.tag[i] = (uint8_t)next_u32();
                f.payload = payload;
                len = sn_encode_frame(&f, input + n, sizeof input - n);
                if (how == 1 && len) input[n + next_u32() % len] ^= (uint8_t)(1u << (next_u32() % 8u));
                if (how == 2 && len) len = 1 + next_u32() % len;
                n += len;
            } else if (how < 6) {
                input[n++] = SN_START_BYTE;
                input[n++] = (uint8_t)next_u32();
            } else {
                size_t k = next_u32() % 24u;
                while (k-- && n < sizeof input) input[n++] = (uint8_t)next_u32();
            }
        }
        LLVMFuzzerTestOneInput(input, n);
    }
    printf("%ld inputs, no failure\n", runs);
    return 0;
}
#endif
