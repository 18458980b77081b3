/*
 * rthcp_pty_device: the reference firmware core (../rthcp_device.c) on a PC.
 *
 * Opens a pseudo-terminal, prints the path of its slave side on stdout (the "port" a host
 * opens, as it would open /dev/ttyACM0), and runs the device at 50 Hz on absolute
 * CLOCK_MONOTONIC deadlines, with a trivial plant in place of the pendulum: the rotor
 * turns at a speed proportional to the applied voltage (a positive voltage drives the
 * counts down, as on the robot) and the pendulum deflects while the rotor moves. That is
 * enough to see commands take effect; it is not a model of the pendulum (the Python
 * emulator, `rthcp firmware-emulator --pty`, drives the simulated twin).
 *
 *   rthcp_pty_device [--protocol-version N] [--ticks N]
 *
 * --protocol-version: announce this version (to see a host refuse a mismatch);
 * --ticks: stop after N ticks (0, the default: until SIGINT/SIGTERM).
 *
 * POSIX with clock_nanosleep: Linux (macOS has none). Build: see ../Makefile.
 */
#define _XOPEN_SOURCE 600   /* posix_openpt, grantpt, unlockpt, ptsname, clock_nanosleep */

#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "../rthcp_device.h"

#define PERIOD_NS 20000000L          /* 50 Hz, the protocol's tick */
#define RX_CHUNK 256
#define COUNTS_PER_MV_TICK 50        /* plant: 1 V turns the rotor 20 counts per tick */

static volatile sig_atomic_t stop_requested = 0;

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

typedef struct {
    int fd;
    unsigned long dropped_bytes;
} port_t;

/* The pty's master is non-blocking: when no host reads, the kernel buffer fills and the
 * rest is dropped, as a UART with nobody listening would, instead of stalling the tick. */
static void write_port(void *ctx, const uint8_t *data, size_t len)
{
    port_t *port = (port_t *)ctx;
    while (len > 0) {
        ssize_t n = write(port->fd, data, len);
        if (n < 0) {
            if (errno == EINTR) {
                continue;
            }
            port->dropped_bytes += (unsigned long)len;
            return;
        }
        data += n;
        len -= (size_t)n;
    }
}

static uint64_t ns_of(const struct timespec *t)
{
    return (uint64_t)t->tv_sec * 1000000000u + (uint64_t)t->tv_nsec;
}

static struct timespec timespec_of(uint64_t ns)
{
    struct timespec t;
    t.tv_sec = (time_t)(ns / 1000000000u);
    t.tv_nsec = (long)(ns % 1000000000u);
    return t;
}

static uint64_t now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return ns_of(&t);
}

/* Raw mode on the slave: no echo (the host would read its own frames back), no line
 * buffering, no CR/LF translation; a host's serial library sets this too, but bytes can
 * arrive before it opens the port. */
static int make_raw(int fd)
{
    struct termios tio;
    if (tcgetattr(fd, &tio) != 0) {
        return -1;
    }
    tio.c_iflag &= ~(tcflag_t)(IGNBRK | BRKINT | PARMRK | ISTRIP | INLCR | IGNCR | ICRNL | IXON);
    tio.c_oflag &= ~(tcflag_t)OPOST;
    tio.c_lflag &= ~(tcflag_t)(ECHO | ECHONL | ICANON | ISIG | IEXTEN);
    tio.c_cflag &= ~(tcflag_t)(CSIZE | PARENB);
    tio.c_cflag |= CS8;
    tio.c_cc[VMIN] = 1;
    tio.c_cc[VTIME] = 0;
    return tcsetattr(fd, TCSANOW, &tio);
}

static int parse_long(const char *text, long lo, long hi, long *out)
{
    char *end;
    long v;
    errno = 0;
    v = strtol(text, &end, 10);
    if (errno != 0 || end == text || *end != '\0' || v < lo || v > hi) {
        return 0;
    }
    *out = v;
    return 1;
}

static void usage(FILE *to)
{
    fprintf(to, "usage: rthcp_pty_device [--protocol-version N (0..255)] [--ticks N]\n");
}

int main(int argc, char **argv)
{
    long protocol_version = RTHCP_PROTOCOL_VERSION, ticks = 0;
    int master, slave, i;
    const char *slave_path;
    port_t port;
    rthcp_device_t dev;
    rthcp_device_info_t info;
    uint64_t t0_ns, deadline_ns;
    long done = 0, overruns = 0;
    int64_t rotor = 0;
    int32_t last_rotor = 0;
    struct sigaction sa;

    for (i = 1; i < argc; ++i) {
        if (strcmp(argv[i], "--protocol-version") == 0 && i + 1 < argc) {
            if (!parse_long(argv[++i], 0, 255, &protocol_version)) {
                fprintf(stderr, "rthcp_pty_device: --protocol-version %s: must be an integer "
                        "in [0, 255]\n", argv[i]);
                return 2;
            }
        } else if (strcmp(argv[i], "--ticks") == 0 && i + 1 < argc) {
            if (!parse_long(argv[++i], 0, 0x7FFFFFFFL, &ticks)) {
                fprintf(stderr, "rthcp_pty_device: --ticks %s: must be an integer >= 0\n",
                        argv[i]);
                return 2;
            }
        } else if (strcmp(argv[i], "--help") == 0 || strcmp(argv[i], "-h") == 0) {
            usage(stdout);
            return 0;
        } else {
            fprintf(stderr, "rthcp_pty_device: unknown or incomplete argument %s\n", argv[i]);
            usage(stderr);
            return 2;
        }
    }

    master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) != 0 || unlockpt(master) != 0 ||
            (slave_path = ptsname(master)) == NULL) {
        perror("rthcp_pty_device: cannot create a pseudo-terminal");
        return 1;
    }
    /* Holding the slave open keeps the master usable while no host has the port open
     * (otherwise reads fail with EIO between two host sessions). */
    slave = open(slave_path, O_RDWR | O_NOCTTY);
    if (slave < 0 || make_raw(slave) != 0) {
        perror("rthcp_pty_device: cannot set up the pty's slave side");
        return 1;
    }
    if (fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK) != 0) {
        perror("rthcp_pty_device: fcntl");
        return 1;
    }

    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);

    port.fd = master;
    port.dropped_bytes = 0;
    info.protocol_version = (uint8_t)protocol_version;
    info.firmware_version[0] = 0;
    info.firmware_version[1] = 1;
    info.firmware_version[2] = 0;
    info.firmware_name = "rthcp-c-pty";
    info.hardware_max_mv = RTHCP_DEFAULT_HARDWARE_MAX_MV;
    rthcp_device_init(&dev, &info, write_port, &port);

    printf("%s\n", slave_path);   /* the one line a caller waits for */
    fflush(stdout);
    fprintf(stderr, "rthcp_pty_device: protocol v%ld, 50 Hz, open %s\n",
            protocol_version, slave_path);

    t0_ns = now_ns();
    deadline_ns = t0_ns;
    while (!stop_requested && (ticks == 0 || done < ticks)) {
        uint64_t now = now_ns();
        if (now >= deadline_ns) {
            int16_t mv;
            int32_t counts = (int32_t)(uint32_t)(uint64_t)rotor;   /* a 32-bit counter */
            /* Read the encoders, choose and send (the core), then "drive the motor". */
            mv = rthcp_device_tick(&dev, (now - t0_ns) / 1000u, counts,
                                   last_rotor - counts, NULL);
            last_rotor = counts;
            rotor -= mv / COUNTS_PER_MV_TICK;
            ++done;
            deadline_ns += PERIOD_NS;
            if (now > deadline_ns + 5u * (uint64_t)PERIOD_NS) {
                ++overruns;              /* starved by the OS: restart the clock, no burst */
                deadline_ns = now + PERIOD_NS;
            }
            continue;
        }
        /* Until the deadline: take the host's bytes as they come (a Command takes effect
         * at the next tick), then sleep the last fraction of a millisecond exactly. */
        {
            uint64_t left_ns = deadline_ns - now;
            struct pollfd pfd;
            pfd.fd = master;
            pfd.events = POLLIN;
            pfd.revents = 0;
            if (left_ns >= 1000000u) {
                int ready = poll(&pfd, 1, (int)(left_ns / 1000000u));
                if (ready > 0 && (pfd.revents & POLLIN)) {
                    uint8_t buf[RX_CHUNK];
                    ssize_t n = read(master, buf, sizeof buf);
                    if (n > 0) {
                        rthcp_device_receive(&dev, buf, (size_t)n, (now_ns() - t0_ns) / 1000u);
                        continue;
                    }
                }
                if (ready == 0 || (ready < 0 && errno == EINTR)) {
                    continue;
                }
            }
            /* Under a millisecond left, or the port reports an error: sleep to the
             * deadline rather than spin on it. */
            {
                struct timespec at = timespec_of(deadline_ns);
                while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &at, NULL) == EINTR &&
                       !stop_requested) {
                }
            }
        }
    }
    fprintf(stderr, "rthcp_pty_device: stopped after %ld ticks (%ld overruns, %lu bytes "
            "dropped, %lu frames received, %lu refused)\n", done, overruns,
            port.dropped_bytes, (unsigned long)dev.parser.frames,
            (unsigned long)dev.parser.refused);
    close(slave);
    close(master);
    return 0;
}
