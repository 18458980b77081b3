/*
 * rthcp_device.c: frames, parser and device state machine of the rthcp serial protocol,
 * version 1. See rthcp_device.h for the API and docs/protocol.md for the
 * specification; rthcp_core/emulator.py is the behavioural reference for the device.
 *
 * Written for 8-bit MCUs too: int may be 16 bits, so every shift and product that can
 * exceed 16 bits is done on an explicitly widened unsigned type.
 */
#include "rthcp_device.h"

#include <string.h>

/* ------------------------------------------------------------------------- bytes */

static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v)
{
    put_u16(p, (uint16_t)(v & 0xFFFFu));
    put_u16(p + 2, (uint16_t)(v >> 16));
}

static void put_u64(uint8_t *p, uint64_t v)
{
    put_u32(p, (uint32_t)(v & 0xFFFFFFFFu));
    put_u32(p + 4, (uint32_t)(v >> 32));
}

static uint16_t get_u16(const uint8_t *p)
{
    return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)get_u16(p) | ((uint32_t)get_u16(p + 2) << 16);
}

static uint64_t get_u64(const uint8_t *p)
{
    return (uint64_t)get_u32(p) | ((uint64_t)get_u32(p + 4) << 32);
}

/* Two's complement by arithmetic: converting an out-of-range unsigned value to a signed
 * type is implementation-defined in C99, this is not. */
static int16_t to_i16(uint16_t v)
{
    return v <= 0x7FFFu ? (int16_t)v : (int16_t)(-(int16_t)(uint16_t)~v - 1);
}

static int32_t to_i32(uint32_t v)
{
    return v <= 0x7FFFFFFFu ? (int32_t)v : (int32_t)(-(int32_t)~v - 1);
}

static int printable(uint8_t c)
{
    return c >= 0x20u && c <= 0x7Eu;
}

/* ------------------------------------------------------------------------- CRC */

uint16_t rthcp_crc16(const uint8_t *data, size_t len)
{
    /* Bitwise rather than a 512-byte table: RAM is scarce on small MCUs and at most a few
     * hundred bytes per tick go through it. */
    uint16_t crc = 0xFFFFu;
    size_t i;
    for (i = 0; i < len; ++i) {
        uint8_t bit;
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (bit = 0; bit < 8u; ++bit) {
            if (crc & 0x8000u) {
                crc = (uint16_t)((uint16_t)(crc << 1) ^ 0x1021u);
            } else {
                crc = (uint16_t)(crc << 1);
            }
        }
    }
    return crc;
}

/* ------------------------------------------------------------------------- encode */

/* Copies up to max characters of text (stopping at its NUL), non-printable ones as '?',
 * and returns how many it wrote. */
static size_t put_text(uint8_t *out, const char *text, size_t max)
{
    size_t n = 0;
    while (n < max && text[n] != '\0') {
        uint8_t c = (uint8_t)text[n];
        out[n] = printable(c) ? c : (uint8_t)'?';
        ++n;
    }
    return n;
}

size_t rthcp_encode(const rthcp_msg_t *msg, uint8_t *out)
{
    uint8_t *payload = out + RTHCP_HEADER_SIZE;
    size_t length;
    uint16_t crc;

    switch (msg->type) {
    case RTHCP_HELLO: {
        const rthcp_hello_t *h = &msg->as.hello;
        size_t n;
        payload[0] = h->protocol_version;
        payload[1] = h->firmware_version[0];
        payload[2] = h->firmware_version[1];
        payload[3] = h->firmware_version[2];
        n = put_text(payload + 4, h->firmware_name, RTHCP_NAME_SIZE);
        memset(payload + 4 + n, 0, RTHCP_NAME_SIZE - n);   /* NUL padding */
        length = RTHCP_HELLO_SIZE;
        break;
    }
    case RTHCP_CONFIG:
        put_u32(payload, msg->as.config.counts_per_rev);
        put_u16(payload + 4, msg->as.config.max_voltage_mv);
        put_u16(payload + 6, msg->as.config.watchdog_ms);
        length = RTHCP_CONFIG_SIZE;
        break;
    case RTHCP_STATE: {
        const rthcp_state_t *s = &msg->as.state;
        put_u32(payload, s->seq);
        put_u64(payload + 4, s->device_time_us);
        put_u32(payload + 12, (uint32_t)s->rotor_counts);     /* modular: two's complement */
        put_u32(payload + 16, (uint32_t)s->pendulum_counts);
        put_u16(payload + 20, (uint16_t)s->applied_voltage_mv);
        put_u16(payload + 22, s->flags);
        length = RTHCP_STATE_SIZE;
        break;
    }
    case RTHCP_COMMAND:
        put_u32(payload, msg->as.command.seq);
        put_u16(payload + 4, (uint16_t)msg->as.command.voltage_mv);
        length = RTHCP_COMMAND_SIZE;
        break;
    case RTHCP_FAULT:
        put_u16(payload, msg->as.fault.code);
        length = RTHCP_FAULT_MIN_SIZE
                 + put_text(payload + 2, msg->as.fault.detail, RTHCP_MAX_DETAIL);
        break;
    default:
        return 0;
    }
    out[0] = (uint8_t)RTHCP_START_BYTE;
    out[1] = msg->type;
    out[2] = (uint8_t)length;
    crc = rthcp_crc16(out, RTHCP_HEADER_SIZE + length);
    put_u16(out + RTHCP_HEADER_SIZE + length, crc);
    return RTHCP_HEADER_SIZE + length + RTHCP_CRC_SIZE;
}

/* ------------------------------------------------------------------------- decode */

/* The payload sizes a type allows; 0 for an unknown type. */
static int payload_range(uint8_t type, uint8_t *lo, uint8_t *hi)
{
    switch (type) {
    case RTHCP_HELLO: *lo = *hi = RTHCP_HELLO_SIZE; return 1;
    case RTHCP_CONFIG: *lo = *hi = RTHCP_CONFIG_SIZE; return 1;
    case RTHCP_STATE: *lo = *hi = RTHCP_STATE_SIZE; return 1;
    case RTHCP_COMMAND: *lo = *hi = RTHCP_COMMAND_SIZE; return 1;
    case RTHCP_FAULT: *lo = RTHCP_FAULT_MIN_SIZE; *hi = RTHCP_FAULT_MAX_SIZE; return 1;
    default: return 0;
    }
}

int rthcp_decode_payload(uint8_t type, const uint8_t *payload, size_t len, rthcp_msg_t *out)
{
    uint8_t lo, hi;
    size_t i;
    if (!payload_range(type, &lo, &hi) || len < lo || len > hi) {
        return 0;
    }
    memset(out, 0, sizeof *out);
    out->type = type;
    switch (type) {
    case RTHCP_HELLO: {
        /* The name is NUL-padded: text, then only NULs. A NUL inside the text, or a byte
         * that is not printable, means this was not written by an encoder. */
        size_t end = RTHCP_NAME_SIZE;
        const uint8_t *name = payload + 4;
        while (end > 0 && name[end - 1] == 0u) {
            --end;
        }
        for (i = 0; i < end; ++i) {
            if (!printable(name[i])) {
                return 0;
            }
            out->as.hello.firmware_name[i] = (char)name[i];
        }
        out->as.hello.protocol_version = payload[0];
        out->as.hello.firmware_version[0] = payload[1];
        out->as.hello.firmware_version[1] = payload[2];
        out->as.hello.firmware_version[2] = payload[3];
        return 1;
    }
    case RTHCP_CONFIG:
        out->as.config.counts_per_rev = get_u32(payload);
        out->as.config.max_voltage_mv = get_u16(payload + 4);
        out->as.config.watchdog_ms = get_u16(payload + 6);
        return 1;
    case RTHCP_STATE:
        out->as.state.seq = get_u32(payload);
        out->as.state.device_time_us = get_u64(payload + 4);
        out->as.state.rotor_counts = to_i32(get_u32(payload + 12));
        out->as.state.pendulum_counts = to_i32(get_u32(payload + 16));
        out->as.state.applied_voltage_mv = to_i16(get_u16(payload + 20));
        out->as.state.flags = get_u16(payload + 22);
        return 1;
    case RTHCP_COMMAND:
        out->as.command.seq = get_u32(payload);
        out->as.command.voltage_mv = to_i16(get_u16(payload + 4));
        return 1;
    default: /* RTHCP_FAULT: the detail is not padded, so no NUL at all */
        out->as.fault.code = get_u16(payload);
        for (i = RTHCP_FAULT_MIN_SIZE; i < len; ++i) {
            if (!printable(payload[i])) {
                return 0;
            }
            out->as.fault.detail[i - RTHCP_FAULT_MIN_SIZE] = (char)payload[i];
        }
        return 1;
    }
}

/* ------------------------------------------------------------------------- parser */

void rthcp_parser_init(rthcp_parser_t *parser)
{
    memset(parser, 0, sizeof *parser);
}

static void parser_drop(rthcp_parser_t *p, uint8_t n)
{
    memmove(p->buf, p->buf + n, (size_t)(p->len - n));
    p->len = (uint8_t)(p->len - n);
    p->skipped_bytes += n;
}

/* Refusing a candidate drops only its start byte (docs/protocol.md, "Resynchronisation"): a valid
 * frame that began inside the refused bytes is then still found. */
static void parser_refuse(rthcp_parser_t *p)
{
    p->refused++;
    parser_drop(p, 1);
}

/* Consumes what the buffer holds until it is empty or an incomplete candidate that
 * starts with the start byte. Its length is then below that candidate's frame size
 * (at most RTHCP_MAX_FRAME), so there is always room for the next byte. */
static void parser_run(rthcp_parser_t *p, rthcp_on_message_fn on_message, void *ctx)
{
    for (;;) {
        uint8_t start = 0, lo, hi, length;
        size_t body;
        rthcp_msg_t msg;

        while (start < p->len && p->buf[start] != RTHCP_START_BYTE) {
            ++start;
        }
        if (start > 0) {
            parser_drop(p, start);
        }
        if (p->len < 2u) {
            return;
        }
        if (!payload_range(p->buf[1], &lo, &hi)) {       /* unknown type: from byte 2 */
            parser_refuse(p);
            continue;
        }
        if (p->len < RTHCP_HEADER_SIZE) {
            return;
        }
        length = p->buf[2];                              /* length: from the header alone */
        if (length > RTHCP_MAX_PAYLOAD || length < lo || length > hi) {
            parser_refuse(p);
            continue;
        }
        body = RTHCP_HEADER_SIZE + (size_t)length;
        if (p->len < body + RTHCP_CRC_SIZE) {
            return;                                      /* wait for the rest */
        }
        if (rthcp_crc16(p->buf, body) != get_u16(p->buf + body) ||
                !rthcp_decode_payload(p->buf[1], p->buf + RTHCP_HEADER_SIZE, length, &msg)) {
            parser_refuse(p);
            continue;
        }
        /* Remove the frame before the callback: it may feed the parser again. */
        memmove(p->buf, p->buf + body + RTHCP_CRC_SIZE, p->len - body - RTHCP_CRC_SIZE);
        p->len = (uint8_t)(p->len - body - RTHCP_CRC_SIZE);
        p->frames++;
        if (on_message != NULL) {
            on_message(ctx, &msg);
        }
    }
}

void rthcp_parser_feed(rthcp_parser_t *parser, const uint8_t *data, size_t len,
                       rthcp_on_message_fn on_message, void *ctx)
{
    size_t i;
    for (i = 0; i < len; ++i) {
        if (parser->len == 0 && data[i] != RTHCP_START_BYTE) {
            parser->skipped_bytes++;                     /* line noise between frames */
            continue;
        }
        parser->buf[parser->len++] = data[i];
        parser_run(parser, on_message, ctx);
    }
}

/* ------------------------------------------------------------------------- text */

/* A bounded string builder for Fault details: printf is too big for small MCUs and some
 * of their C libraries print no 32-bit integers. */
typedef struct {
    char *out;
    size_t len;
} text_t;

static void text_str(text_t *t, const char *s)
{
    while (*s != '\0' && t->len < RTHCP_MAX_DETAIL) {
        t->out[t->len++] = *s++;
    }
    t->out[t->len] = '\0';
}

static void text_uint(text_t *t, uint32_t v)
{
    char digits[11];
    size_t n = 0;
    do {
        digits[n++] = (char)('0' + (int)(v % 10u));
        v /= 10u;
    } while (v != 0u);
    while (n > 0 && t->len < RTHCP_MAX_DETAIL) {
        t->out[t->len++] = digits[--n];
    }
    t->out[t->len] = '\0';
}

/* ------------------------------------------------------------------------- device */

size_t rthcp_device_size(void)
{
    return sizeof(rthcp_device_t);
}

/* Same bounds and wording as the emulator (rthcp_core/emulator.py, _config_problem). */
size_t rthcp_config_problem(const rthcp_config_t *cfg, uint16_t hardware_max_mv, char *out)
{
    text_t t;
    t.out = out;
    t.len = 0;
    out[0] = '\0';
    if (cfg->counts_per_rev < 1u) {
        text_str(&t, "counts_per_rev=");
        text_uint(&t, cfg->counts_per_rev);
        text_str(&t, " must be >= 1");
    } else if (cfg->max_voltage_mv == 0u || cfg->max_voltage_mv > hardware_max_mv) {
        text_str(&t, "max_voltage_mv=");
        text_uint(&t, cfg->max_voltage_mv);
        text_str(&t, " not in (0, ");
        text_uint(&t, hardware_max_mv);
        text_str(&t, "]");
    } else if (cfg->watchdog_ms < 10u || cfg->watchdog_ms > 10000u) {
        text_str(&t, "watchdog_ms=");
        text_uint(&t, cfg->watchdog_ms);
        text_str(&t, " not in [10, 10000]");
    }
    return t.len;
}

static void device_send(rthcp_device_t *dev, const rthcp_msg_t *msg)
{
    uint8_t frame[RTHCP_MAX_FRAME];
    size_t n = rthcp_encode(msg, frame);
    if (dev->write != NULL && n > 0) {
        dev->write(dev->write_ctx, frame, n);
    }
}

/* Every Fault sets the FAULT flag of the next State, so a host that lost the Fault frame
 * still learns that one was sent. */
static void device_fault(rthcp_device_t *dev, uint16_t code, const text_t *detail)
{
    rthcp_msg_t msg;
    memset(&msg, 0, sizeof msg);
    msg.type = RTHCP_FAULT;
    msg.as.fault.code = code;
    memcpy(msg.as.fault.detail, detail->out, detail->len + 1);
    dev->fault_sent = 1;
    device_send(dev, &msg);
}

static void device_fault_str(rthcp_device_t *dev, uint16_t code, const char *detail)
{
    char buf[RTHCP_MAX_DETAIL + 1];
    text_t t;
    t.out = buf;
    t.len = 0;
    text_str(&t, detail);
    device_fault(dev, code, &t);
}

void rthcp_device_init(rthcp_device_t *dev, const rthcp_device_info_t *info,
                       rthcp_write_fn write, void *write_ctx)
{
    size_t n = 0;
    memset(dev, 0, sizeof *dev);
    dev->hello.protocol_version = info->protocol_version;
    memcpy(dev->hello.firmware_version, info->firmware_version, 3);
    while (info->firmware_name != NULL && n < RTHCP_NAME_SIZE &&
           info->firmware_name[n] != '\0') {
        dev->hello.firmware_name[n] = info->firmware_name[n];
        ++n;
    }
    dev->hardware_max_mv = info->hardware_max_mv;
    dev->write = write;
    dev->write_ctx = write_ctx;
    rthcp_parser_init(&dev->parser);
}

/* The Command and the clamp flag belong to one Config: a new Config (accepted or not) or
 * a Hello of another version starts from 0 V, so an old Command never resumes under a
 * Config whose watchdog has not been armed yet. */
static void device_forget_command(rthcp_device_t *dev)
{
    dev->command_mv = 0;
    dev->clamped = 0;
    dev->commanded = 0;
    dev->watchdog_tripped = 0;
}

static void on_hello(rthcp_device_t *dev, const rthcp_hello_t *host)
{
    rthcp_msg_t msg;
    memset(&msg, 0, sizeof msg);
    msg.type = RTHCP_HELLO;
    msg.as.hello = dev->hello;
    device_send(dev, &msg);   /* answered at any time: a host may reconnect without a reset */
    dev->host_version_ok = host->protocol_version == dev->hello.protocol_version;
    dev->version_mismatch = !dev->host_version_ok;
    if (dev->version_mismatch) {
        char buf[RTHCP_MAX_DETAIL + 1];
        text_t t;
        t.out = buf;
        t.len = 0;
        dev->configured = 0;      /* a host of another version must not drive the motor */
        device_forget_command(dev);
        text_str(&t, "host v");
        text_uint(&t, host->protocol_version);
        text_str(&t, ", firmware v");
        text_uint(&t, dev->hello.protocol_version);
        device_fault(dev, RTHCP_FAULT_VERSION_MISMATCH, &t);
    }
}

static void on_config(rthcp_device_t *dev, const rthcp_config_t *cfg)
{
    char buf[RTHCP_MAX_DETAIL + 1];
    rthcp_msg_t echo;
    if (!dev->host_version_ok) {
        /* Only a host that spoke our version may configure us (as the emulator). */
        device_fault_str(dev, RTHCP_FAULT_VERSION_MISMATCH, "Config before a matching Hello");
        return;
    }
    device_forget_command(dev);
    if (rthcp_config_problem(cfg, dev->hardware_max_mv, buf) > 0) {
        text_t t;
        t.out = buf;
        t.len = strlen(buf);
        dev->configured = 0;
        device_fault(dev, RTHCP_FAULT_BAD_CONFIG, &t);
        return;
    }
    dev->config = *cfg;
    dev->configured = 1;
    dev->not_configured_reported = 0;
    memset(&echo, 0, sizeof echo);
    echo.type = RTHCP_CONFIG;
    echo.as.config = *cfg;
    device_send(dev, &echo);   /* the host compares the echo with what it asked for */
}

static void on_command(rthcp_device_t *dev, const rthcp_command_t *cmd)
{
    int32_t limit, mv;
    if (!dev->configured) {
        if (!dev->not_configured_reported) {    /* once, not at 50 Hz */
            dev->not_configured_reported = 1;
            device_fault_str(dev, RTHCP_FAULT_NOT_CONFIGURED, "Command before Config");
        }
        return;
    }
    limit = (int32_t)dev->config.max_voltage_mv;
    mv = (int32_t)cmd->voltage_mv;
    dev->clamped = mv > limit || mv < -limit;
    if (mv > limit) {
        mv = limit;
    } else if (mv < -limit) {
        mv = -limit;
    }
    dev->command_mv = (int16_t)mv;
    dev->commanded = 1;                         /* arms the watchdog ... */
    dev->last_command_us = dev->rx_time_us;
    dev->watchdog_tripped = 0;                  /* ... and a new Command clears it */
}

static void device_on_message(void *ctx, const rthcp_msg_t *msg)
{
    rthcp_device_t *dev = (rthcp_device_t *)ctx;
    switch (msg->type) {
    case RTHCP_HELLO: on_hello(dev, &msg->as.hello); break;
    case RTHCP_CONFIG: on_config(dev, &msg->as.config); break;
    case RTHCP_COMMAND: on_command(dev, &msg->as.command); break;
    default: break;   /* State and Fault only ever go the other way */
    }
}

void rthcp_device_receive(rthcp_device_t *dev, const uint8_t *data, size_t len,
                          uint64_t now_us)
{
    dev->rx_time_us = now_us;
    rthcp_parser_feed(&dev->parser, data, len, device_on_message, dev);
}

int16_t rthcp_device_tick(rthcp_device_t *dev, uint64_t now_us, int32_t rotor_counts,
                          int32_t pendulum_counts, rthcp_state_t *state_out)
{
    rthcp_msg_t msg;
    uint16_t flags = 0;
    /* The watchdog runs from the first Command after a Config. A clock that went back
     * (a caller's mistake) must not trip it through unsigned wrap-around. */
    if (dev->configured && dev->commanded && now_us >= dev->last_command_us &&
            now_us - dev->last_command_us > (uint64_t)dev->config.watchdog_ms * 1000u) {
        if (!dev->watchdog_tripped) {
            char buf[RTHCP_MAX_DETAIL + 1];
            text_t t;
            t.out = buf;
            t.len = 0;
            dev->watchdog_tripped = 1;
            text_str(&t, "no command for ");
            text_uint(&t, dev->config.watchdog_ms);
            text_str(&t, " ms");
            device_fault(dev, RTHCP_FAULT_WATCHDOG, &t);   /* once per trip */
        }
        dev->command_mv = 0;
    }
    dev->output_mv = dev->configured ? dev->command_mv : 0;

    if (dev->configured) flags |= RTHCP_FLAG_CONFIGURED;
    if (dev->watchdog_tripped) flags |= RTHCP_FLAG_WATCHDOG;
    if (dev->clamped) flags |= RTHCP_FLAG_CLAMPED;
    if (dev->fault_sent) flags |= RTHCP_FLAG_FAULT;
    if (dev->version_mismatch) flags |= RTHCP_FLAG_VERSION_MISMATCH;
    dev->fault_sent = 0;

    memset(&msg, 0, sizeof msg);
    msg.type = RTHCP_STATE;
    msg.as.state.seq = dev->seq;
    msg.as.state.device_time_us = now_us;
    msg.as.state.rotor_counts = rotor_counts;
    msg.as.state.pendulum_counts = pendulum_counts;
    msg.as.state.applied_voltage_mv = dev->output_mv;
    msg.as.state.flags = flags;
    device_send(dev, &msg);
    if (state_out != NULL) {
        *state_out = msg.as.state;
    }
    dev->seq++;                                   /* wraps at 2^32, as the spec says */
    return dev->output_mv;
}
