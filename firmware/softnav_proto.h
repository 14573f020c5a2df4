/*
 * softnav pump/tracker link, protocol version 3: reference codec, frame parser and session MACs.
 *
 * C99, no allocation, no floating point, no libc beyond <stdint.h>/<stddef.h>/<string.h>:
 * fits an AVR (Arduino) or a Cortex-M (STM32). The specification is docs/protocol.md;
 * the Python codec (softnav/plant/protocol.py) is the other implementation, and
 * tests/firmware/test_c_codec.py checks that both agree bit for bit.
 *
 * Frame: A5 | len | addr | session u16 | seq u32 | msg id | payload[len] | tag[8] | CRC-16/MODBUS u16
 * (all little-endian; the tag is the BLAKE2s-64 MAC of bytes 1 .. 9+len under the session key,
 * zeros outside a session; the CRC covers bytes 1 .. 17+len).
 *
 * Random source: the device draws its boot id, each session id and each session's device
 * nonce from a hardware random number generator (never a seed, never a counter). The codec
 * itself needs none; the firmware provides
 *     int sn_random_bytes(uint8_t *out, size_t n);   (0 on success)
 * declared below, e.g. on the STM32 RNG peripheral or the RP2040 ROSC, and a device that
 * cannot draw must not open a session.
 */
#ifndef SOFTNAV_PROTO_H
#define SOFTNAV_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define SN_PROTOCOL_VERSION 3u
#define SN_START_BYTE 0xA5u
#define SN_HEADER_SIZE 10u
#define SN_TAG_SIZE 8u
#define SN_KEY_SIZE 16u
#define SN_HOST_KEY_SIZE 16u
#define SN_CRC_SIZE 2u
#define SN_FRAME_OVERHEAD (SN_HEADER_SIZE + SN_TAG_SIZE + SN_CRC_SIZE)
#define SN_MAX_PAYLOAD 255u
#define SN_MAX_FRAME (SN_FRAME_OVERHEAD + SN_MAX_PAYLOAD)
#define SN_MAX_CHAMBERS 8u

#define SN_ADDR_PUMP 0x01u
#define SN_ADDR_TRACKER 0x02u
#define SN_NO_SESSION 0u

/* "no valid reading" in a signed field / in the u64 tracker time */
#define SN_INVALID_I32 ((int32_t)(-2147483647 - 1))
#define SN_INVALID_U64 UINT64_C(0xFFFFFFFFFFFFFFFF)

/* message ids: requests < 0x80, replies >= 0x80 */
enum sn_msg_id {
    SN_HELLO = 0x01,
    SN_ARM = 0x02,
    SN_VENT = 0x03,
    SN_SET_PRESSURE = 0x04,
    SN_HEARTBEAT = 0x05,
    SN_GET_STATE = 0x06,
    SN_GET_POSE = 0x07,
    SN_RESET_FAULT = 0x08,
    SN_BYE = 0x09,
    SN_TARE = 0x0A,
    SN_ACK = 0x80,
    SN_HELLO_REPLY = 0x81,
    SN_STATE = 0x86,
    SN_POSE = 0x87,
    SN_ERROR = 0xFF
};

enum sn_error_code {
    SN_E_UNKNOWN_MESSAGE = 1,
    SN_E_BAD_PAYLOAD = 2,
    SN_E_OUT_OF_RANGE = 3,
    SN_E_NOT_ARMED = 4,
    SN_E_FAULT_LATCHED = 5,
    SN_E_NO_SESSION = 6,
    SN_E_VERSION_MISMATCH = 7,
    SN_E_BUSY = 8,
    SN_E_FAULT_MISMATCH = 9,
    SN_E_INTERNAL = 10,
    SN_E_STALE = 11,
    SN_E_NOT_SETTLED = 12
};

enum sn_fault_code {
    SN_F_NONE = 0,
    SN_F_OVERPRESSURE = 1,
    SN_F_SENSOR = 2,
    SN_F_WATCHDOG = 3,
    SN_F_SENSOR_PV = 4,
    SN_F_INTERNAL = 5
};

/* ------------------------------------------------------------------ CRC, bytes */

uint16_t sn_crc16(const uint8_t *data, size_t n, uint16_t crc); /* start with 0xFFFF */

uint16_t sn_get_u16(const uint8_t *p);
uint32_t sn_get_u32(const uint8_t *p);
int32_t sn_get_i32(const uint8_t *p);
uint64_t sn_get_u64(const uint8_t *p);
void sn_put_u16(uint8_t *p, uint16_t v);
void sn_put_u32(uint8_t *p, uint32_t v);
void sn_put_i32(uint8_t *p, int32_t v);
void sn_put_u64(uint8_t *p, uint64_t v);

/* ---------------------------------------------------------------------- frames */

typedef struct {
    uint8_t addr;
    uint16_t session;
    uint32_t seq;
    uint8_t msg_id;
    uint8_t len;
    const uint8_t *payload; /* into the parser's buffer (valid during the callback) or the caller's */
    uint8_t tag[SN_TAG_SIZE];
} sn_frame_t;

/* Bytes of one frame into out (capacity cap); returns its length, 0 if it does not fit. */
size_t sn_encode_frame(const sn_frame_t *frame, uint8_t *out, size_t cap);

/* ------------------------------------------------------------- MACs (BLAKE2s) */

/* BLAKE2s (RFC 7693): outlen 1..32, keylen 0..32. */
typedef struct {
    uint32_t h[8], t[2];
    uint8_t b[64];
    size_t c, outlen;
} sn_blake2s_t;

int sn_blake2s_init(sn_blake2s_t *s, size_t outlen, const uint8_t *key, size_t keylen);
void sn_blake2s_update(sn_blake2s_t *s, const uint8_t *in, size_t n);
void sn_blake2s_final(sn_blake2s_t *s, uint8_t *out);
int sn_blake2s(uint8_t *out, size_t outlen, const uint8_t *key, size_t keylen, const uint8_t *in, size_t n);

/* The session key: BLAKE2s-128 keyed with the host's secret over
 * "softnav3" | device_nonce u64 | session u16 | boot_id u32 | addr u8. */
void sn_session_key(uint8_t key[SN_KEY_SIZE], const uint8_t host_key[SN_HOST_KEY_SIZE], uint64_t device_nonce,
                    uint16_t session, uint32_t boot_id, uint8_t addr);
/* The frame's tag under key (its current tag field is ignored). */
void sn_frame_tag(const sn_frame_t *frame, const uint8_t key[SN_KEY_SIZE], uint8_t tag[SN_TAG_SIZE]);
/* Set frame->tag under key (NULL: zeros, a frame outside a session). */
void sn_frame_sign(sn_frame_t *frame, const uint8_t *key);
/* 1 if frame->tag is the tag of key (constant time), else 0. */
int sn_frame_verify(const sn_frame_t *frame, const uint8_t key[SN_KEY_SIZE]);

/* Provided by the firmware (not by the codec): n bytes from the hardware random source. */
int sn_random_bytes(uint8_t *out, size_t n);

typedef struct {
    uint32_t frames, garbage_bytes, bad_length, bad_crc, truncated;
} sn_parser_stats_t;

/* Incremental parser, resynchronising on the start byte: a candidate whose length exceeds
 * max_payload or whose CRC fails costs one byte (its start byte is dropped, the rest rescanned). */
typedef struct {
    uint8_t buf[SN_MAX_FRAME];
    uint16_t n;
    uint8_t max_payload;
    sn_parser_stats_t stats;
} sn_parser_t;

typedef void (*sn_frame_cb)(const sn_frame_t *frame, void *ctx);

void sn_parser_init(sn_parser_t *p, uint8_t max_payload);
/* Feed bytes; cb is called once per valid frame, in order. */
void sn_parser_feed(sn_parser_t *p, const uint8_t *data, size_t n, sn_frame_cb cb, void *ctx);
/* End of stream (an idle gap on the line): a held candidate is truncated and the rest rescanned. */
void sn_parser_flush(sn_parser_t *p, sn_frame_cb cb, void *ctx);

/* -------------------------------------------------------------------- messages */

typedef struct { uint8_t version; uint32_t nonce; uint8_t host_key[SN_HOST_KEY_SIZE]; } sn_hello_t;
typedef struct {
    uint8_t version, kind, n_chambers;
    uint16_t session;
    uint32_t boot_id, nonce;
    int32_t u_max_pa;
    uint32_t slew_pa_s, watchdog_us;
    uint64_t device_nonce;
} sn_hello_reply_t;
typedef struct { uint8_t n; int32_t setpoint_pa[SN_MAX_CHAMBERS]; } sn_set_pressure_t;
typedef struct {
    uint8_t n, armed, fault;
    uint32_t boot_id;
    int32_t measured_pa[SN_MAX_CHAMBERS], setpoint_pa[SN_MAX_CHAMBERS], volume_nl[SN_MAX_CHAMBERS];
} sn_state_t;
typedef struct { uint64_t t_us; int32_t position_um[3]; int32_t axis_q30[3]; } sn_pose_t;
typedef struct { uint8_t fault; } sn_reset_fault_t;
typedef struct { uint8_t msg_id; uint32_t boot_id; } sn_ack_t;
typedef struct { uint8_t code, msg_id; uint32_t boot_id; } sn_error_t;

typedef struct {
    uint8_t msg_id;
    union {
        sn_hello_t hello;
        sn_hello_reply_t hello_reply;
        sn_set_pressure_t set_pressure;
        sn_state_t state;
        sn_pose_t pose;
        sn_reset_fault_t reset_fault;
        sn_ack_t ack;
        sn_error_t error;
    } u; /* unused for the messages without payload */
} sn_msg_t;

/* Decode a payload; 0 on success, -1 if it does not decode (unknown id, wrong length, bad field). */
int sn_decode_message(uint8_t msg_id, const uint8_t *payload, uint8_t len, sn_msg_t *out);
/* Encode into payload (>= SN_MAX_PAYLOAD bytes); returns the payload length, -1 if invalid. */
int sn_encode_message(const sn_msg_t *msg, uint8_t *payload);

#ifdef __cplusplus
}
#endif

#endif /* SOFTNAV_PROTO_H */
