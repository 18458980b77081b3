# Builds the reference firmware's PC targets (the Arduino sketch is built by the Arduino
# IDE or arduino-cli, see arduino/rthcp_furuta/rthcp_furuta.ino).
#
#   make              host device (build/rthcp_pty_device) and shared library of the core
#   make arduino-sync copy the core into the sketch folder (Arduino compiles only that)
#
# Without make, the same with cc:
#   cc -std=c99 -O2 -Wall -Wextra -pedantic -o build/rthcp_pty_device host/rthcp_pty_device.c rthcp_device.c
#   cc -std=c99 -O2 -Wall -Wextra -pedantic -shared -fPIC -o build/librthcp_device.so rthcp_device.c

CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -pedantic
BUILD := build
SKETCH := arduino/rthcp_furuta

all: $(BUILD)/rthcp_pty_device $(BUILD)/librthcp_device.so

$(BUILD)/rthcp_pty_device: host/rthcp_pty_device.c rthcp_device.c rthcp_device.h | $(BUILD)
	$(CC) $(CFLAGS) -o $@ host/rthcp_pty_device.c rthcp_device.c

$(BUILD)/librthcp_device.so: rthcp_device.c rthcp_device.h | $(BUILD)
	$(CC) $(CFLAGS) -shared -fPIC -o $@ rthcp_device.c

$(BUILD):
	mkdir -p $@

arduino-sync:
	cp rthcp_device.c rthcp_device.h $(SKETCH)/

clean:
	rm -rf $(BUILD)

.PHONY: all arduino-sync clean
