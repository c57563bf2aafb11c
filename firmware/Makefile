# Reference firmware of the maglev rig (docs/serial-protocol.md).
#   make host   Linux build on a pty with the simulated plant (host/plant.c, also compiled
#               into the Python package's hal._simplant): build/host/maglev-fw-host
#   make arm    Cortex-M4 cross build of the core (everything but the board glue):
#               build/arm/libmaglevfw.a (Debian: gcc-arm-none-eabi libnewlib-arm-none-eabi)
#   make test   the core's unit tests on the host (build/host/test_core)
CC ?= cc
ARM_CC ?= arm-none-eabi-gcc
ARM_AR ?= arm-none-eabi-ar
ARM_SIZE ?= arm-none-eabi-size
WARN := -Wall -Wextra -Werror -pedantic -Wshadow -Wconversion -Wno-sign-conversion
CFLAGS_HOST := -std=c99 -O2 $(WARN) -Isrc
ARM_FLAGS := -std=c99 -Os $(WARN) -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 \
	-ffunction-sections -fdata-sections -ffreestanding -Isrc
CORE_SRC := src/mlv_proto.c src/mlv_rig.c
CORE_HDR := src/mlv_proto.h src/mlv_rig.h
B := build

.PHONY: all host arm test clean
all: host arm test

host: $(B)/host/maglev-fw-host
$(B)/host/maglev-fw-host: $(CORE_SRC) $(CORE_HDR) host/main.c host/plant.c host/plant.h
	@mkdir -p $(@D)
	$(CC) $(CFLAGS_HOST) -Wno-conversion -ffp-contract=off -o $@ $(CORE_SRC) host/main.c \
		host/plant.c -lm

arm: $(B)/arm/libmaglevfw.a
$(B)/arm/%.o: src/%.c $(CORE_HDR)
	@mkdir -p $(@D)
	$(ARM_CC) $(ARM_FLAGS) -c -o $@ $<
$(B)/arm/libmaglevfw.a: $(B)/arm/mlv_proto.o $(B)/arm/mlv_rig.o
	$(ARM_AR) rcs $@ $^
	$(ARM_SIZE) $^

test: $(B)/host/test_core
	$(B)/host/test_core
$(B)/host/test_core: $(CORE_SRC) $(CORE_HDR) tests/test_core.c
	@mkdir -p $(@D)
	$(CC) $(CFLAGS_HOST) -o $@ $(CORE_SRC) tests/test_core.c

clean:
	rm -rf $(B)
