/*
 * rthcp_device: the firmware side of the rthcp serial protocol, version 1 (docs/protocol.md),
 * as portable C99.
 *
 * No malloc, no hardware, no OS calls: the caller owns every struct, passes the time in,
 * reads the encoders, drives the motor and moves bytes. The same file therefore runs on a
 * microcontroller (firmware/arduino) and on a PC (firmware/host, test/test_firmware.py).
 *
 * Three layers, each usable alone:
 *   - frames: rthcp_crc16, rthcp_encode, rthcp_decode_payload
 *   - rthcp_parser_t: bytes in any chunking -> whole messages, with docs/protocol.md's
 *     refusal and resynchronisation rule
 *   - rthcp_device_t: the device's state machine (session, Config, clamp, watchdog, tick)
 *
 * Multi-byte fields are packed byte by byte, little-endian, never by casting structs,
 * so neither the CPU's byte order nor its struct padding matters.
 */
#ifndef RTHCP_DEVICE_H
#define RTHCP_DEVICE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {   /* the Arduino sketch is C++ */
#endif

#define RTHCP_PROTOCOL_VERSION 1u
#define RTHCP_START_BYTE 0xA5u
#define RTHCP_HEADER_SIZE 3u         /* start, type, length */
#define RTHCP_CRC_SIZE 2u
#define RTHCP_MAX_PAYLOAD 64u        /* a longer declared length is refused from the header */
#define RTHCP_NAME_SIZE 16u          /* Hello.firmware_name, NUL-padded printable ASCII */
#define RTHCP_MAX_DETAIL 48u         /* Fault.detail, printable ASCII */

/* Payload sizes per type (a Fault has 2 + 0..48). */
#define RTHCP_HELLO_SIZE 20u
#define RTHCP_CONFIG_SIZE 8u
#define RTHCP_STATE_SIZE 24u
#define RTHCP_COMMAND_SIZE 6u
#define RTHCP_FAULT_MIN_SIZE 2u
#define RTHCP_FAULT_MAX_SIZE (RTHCP_FAULT_MIN_SIZE + RTHCP_MAX_DETAIL)

/* The longest frame any valid message makes (a Fault with 48 detail bytes): the parser
 * refuses every longer candidate from its header, so this is all it ever buffers. */
#define RTHCP_MAX_FRAME (RTHCP_HEADER_SIZE + RTHCP_FAULT_MAX_SIZE + RTHCP_CRC_SIZE)

enum rthcp_type {
    RTHCP_HELLO = 0x01,
    RTHCP_CONFIG = 0x02,
    RTHCP_STATE = 0x03,
    RTHCP_COMMAND = 0x04,
    RTHCP_FAULT = 0x05
};

/* State.flags bits */
#define RTHCP_FLAG_CONFIGURED 0x0001u        /* a valid Config is in force */
#define RTHCP_FLAG_WATCHDOG 0x0002u          /* commands stopped: output forced to 0 V */
#define RTHCP_FLAG_CLAMPED 0x0004u           /* the last command exceeded max_voltage_mv */
#define RTHCP_FLAG_FAULT 0x0008u             /* a Fault was sent since the previous State */
#define RTHCP_FLAG_VERSION_MISMATCH 0x0010u  /* the host's Hello spoke another version */

/* Fault.code values */
#define RTHCP_FAULT_WATCHDOG 1u
#define RTHCP_FAULT_BAD_CONFIG 2u
#define RTHCP_FAULT_VERSION_MISMATCH 3u
#define RTHCP_FAULT_NOT_CONFIGURED 4u

typedef struct {
    uint8_t protocol_version;
    uint8_t firmware_version[3];                  /* major, minor, patch */
    char firmware_name[RTHCP_NAME_SIZE + 1];      /* NUL-terminated here, NUL-padded on the wire */
} rthcp_hello_t;

typedef struct {
    uint32_t counts_per_rev;
    uint16_t max_voltage_mv;
    uint16_t watchdog_ms;
} rthcp_config_t;

typedef struct {
    uint32_t seq;
    uint64_t device_time_us;
    int32_t rotor_counts;
    int32_t pendulum_counts;
    int16_t applied_voltage_mv;
    uint16_t flags;
} rthcp_state_t;

typedef struct {
    uint32_t seq;
    int16_t voltage_mv;
} rthcp_command_t;

typedef struct {
    uint16_t code;
    char detail[RTHCP_MAX_DETAIL + 1];            /* NUL-terminated here, not on the wire */
} rthcp_fault_t;

typedef struct {
    uint8_t type;                                 /* enum rthcp_type: which member is valid */
    union {
        rthcp_hello_t hello;
        rthcp_config_t config;
        rthcp_state_t state;
        rthcp_command_t command;
        rthcp_fault_t fault;
    } as;
} rthcp_msg_t;

/* ------------------------------------------------------------------------- frames */

/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor). */
uint16_t rthcp_crc16(const uint8_t *data, size_t len);

/* The complete frame of msg into out (at least RTHCP_MAX_FRAME bytes); returns its length,
 * 0 for an unknown msg->type. Text is cut to its field (16 / 48 chars) and any character
 * that is not printable ASCII becomes '?', so the encoder never emits a frame that a
 * receiver would refuse. */
size_t rthcp_encode(const rthcp_msg_t *msg, uint8_t *out);

/* The message of a CRC-checked frame's payload; 1 if it is a valid message, 0 if not
 * (unknown type, wrong length, text that is not printable ASCII). */
int rthcp_decode_payload(uint8_t type, const uint8_t *payload, size_t len, rthcp_msg_t *out);

/* ------------------------------------------------------------------------- parser */

typedef void (*rthcp_on_message_fn)(void *ctx, const rthcp_msg_t *msg);

typedef struct {
    uint8_t buf[RTHCP_MAX_FRAME];  /* the bytes of the current candidate frame */
    uint8_t len;
    uint32_t frames;               /* good frames handed out */
    uint32_t refused;              /* candidate frames refused (each cost one start byte) */
    uint32_t skipped_bytes;        /* bytes dropped while searching for a frame */
} rthcp_parser_t;

void rthcp_parser_init(rthcp_parser_t *parser);

/* Feed bytes; on_message(ctx, msg) is called for every valid frame they complete, in
 * order (msg is only valid during the call). Never fails on any byte content. */
void rthcp_parser_feed(rthcp_parser_t *parser, const uint8_t *data, size_t len,
                       rthcp_on_message_fn on_message, void *ctx);

/* ------------------------------------------------------------------------- device */

/* Sends bytes to the host. Must not block for long: drop bytes rather than stall the
 * control loop (the host resynchronises and counts the lost ticks). */
typedef void (*rthcp_write_fn)(void *ctx, const uint8_t *data, size_t len);

/* What the device says about itself, and what its amplifier can do. */
typedef struct {
    uint8_t protocol_version;      /* RTHCP_PROTOCOL_VERSION (other values: to test a host) */
    uint8_t firmware_version[3];
    const char *firmware_name;     /* printable ASCII, at most 16 characters */
    uint16_t hardware_max_mv;      /* a Config asking for more is refused (Fault 2) */
} rthcp_device_info_t;

#define RTHCP_DEFAULT_HARDWARE_MAX_MV 10000u   /* the emulator's amplifier */

typedef struct {
    rthcp_hello_t hello;           /* our own Hello, sent in answer to every Hello */
    uint16_t hardware_max_mv;
    rthcp_write_fn write;
    void *write_ctx;
    rthcp_parser_t parser;
    uint64_t rx_time_us;           /* time of the bytes being parsed (rthcp_device_receive) */

    uint8_t host_version_ok;       /* a Hello of our version arrived (Config needs one) */
    uint8_t version_mismatch;      /* the latest host Hello spoke another version */
    uint8_t configured;
    rthcp_config_t config;
    int16_t command_mv;            /* latest Command, already clamped */
    uint8_t clamped;
    uint8_t commanded;             /* a Command arrived since the Config: watchdog armed */
    uint64_t last_command_us;
    uint8_t watchdog_tripped;
    uint8_t fault_sent;            /* a Fault went out since the previous State */
    uint8_t not_configured_reported;
    uint32_t seq;
    int16_t output_mv;             /* what the latest tick chose */
} rthcp_device_t;

/* Power-on state: no Config (0 V), seq 0. info is copied; write may be NULL (no output). */
void rthcp_device_init(rthcp_device_t *dev, const rthcp_device_info_t *info,
                       rthcp_write_fn write, void *write_ctx);

/* Bytes from the host, received at now_us (the device clock, microseconds since
 * power-up; the watchdog measures from it). Answers go out through write at once. */
void rthcp_device_receive(rthcp_device_t *dev, const uint8_t *data, size_t len,
                          uint64_t now_us);

/* One tick, in docs/protocol.md's order: the encoders were just read (the arguments); choose
 * the output (the latest Command, or 0 V without a valid Config or after the watchdog
 * tripped); send the State carrying it. Returns the voltage, mV, to drive the motor with
 * until the next tick. state_out (may be NULL) receives the State that was sent. */
int16_t rthcp_device_tick(rthcp_device_t *dev, uint64_t now_us, int32_t rotor_counts,
                          int32_t pendulum_counts, rthcp_state_t *state_out);

/* Why the device refuses cfg, as the Fault 2 detail (NUL-terminated, at most 48 chars,
 * into out of RTHCP_MAX_DETAIL + 1 bytes); returns its length, 0 if cfg is acceptable. */
size_t rthcp_config_problem(const rthcp_config_t *cfg, uint16_t hardware_max_mv, char *out);

/* sizeof(rthcp_device_t), for callers that cannot see the struct (ctypes). */
size_t rthcp_device_size(void);

#ifdef __cplusplus
}
#endif

#endif /* RTHCP_DEVICE_H */
