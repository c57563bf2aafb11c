# Reference firmware of the maglev rig (docs/serial-protocol.md).
#   make host   Linux build on a pty with the simulated plant (host/plant.c, also compiled
#               into the Python package's hal._simplant): build/host/maglev-fw-host
#   make arm    Cortex-M4 cross build of the core (everything but the board glue):
#               build/arm/libmaglevfw.a (Debian: gcc-arm-none-eabi libnewlib-arm-none-eabi)
#   make test   the core's unit tests on the host (build/host/test_core)
#   make qemu   the core on QEMU's netduinoplus2 (STM32F405) with the simulated plant:
#               build/qemu.elf (run it with `python -m tools.qemu_rig`; Debian: qemu-system-arm)
#   make nucleo the core on a Nucleo-F446RE (PORTING.md): build/nucleo.elf, build/nucleo.bin
#               (flash: st-flash write build/nucleo.bin 0x8000000)
CC ?= cc
ARM_CC ?= arm-none-eabi-gcc
ARM_AR ?= arm-none-eabi-ar
ARM_SIZE ?= arm-none-eabi-size
ARM_OBJCOPY ?= arm-none-eabi-objcopy
WARN := -Wall -Wextra -Werror -pedantic -Wshadow -Wconversion -Wno-sign-conversion
CFLAGS_HOST := -std=c99 -O2 $(WARN) -Isrc
ARM_FLAGS := -std=c99 -Os $(WARN) -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 \
	-ffunction-sections -fdata-sections -ffreestanding -Isrc
CORE_SRC := src/mlv_proto.c src/mlv_rig.c
CORE_HDR := src/mlv_proto.h src/mlv_rig.h
B := build

.PHONY: all host arm test qemu nucleo clean
all: host arm test qemu nucleo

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

# The STM32 boards: start-up code, linker script, the USART1 link + TIM2 clock and the text
# lines shared (boards/stm32_link.c, rig_report.c: what QEMU runs is what the Nucleo runs),
# one board file each.
BOARD_FLAGS := $(ARM_FLAGS) -Iboards
BOARD_HDR := $(CORE_HDR) boards/stm32f4.h boards/stm32_link.h boards/rig_report.h
ARM_LINK := -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -nostartfiles \
	--specs=nano.specs -T boards/stm32f4.ld -Wl,--gc-sections -Wl,--no-warn-rwx-segments
STM32_OBJ := $(B)/arm/mlv_proto.o $(B)/arm/mlv_rig.o $(B)/stm32/startup.o $(B)/stm32/stm32_link.o \
	$(B)/stm32/rig_report.o
$(B)/stm32/%.o: boards/%.c $(BOARD_HDR)
	@mkdir -p $(@D)
	$(ARM_CC) $(BOARD_FLAGS) -c -o $@ $<
# the plant as the host build compiles it: doubles (soft-float here), no fused multiply-add
$(B)/stm32/plant.o: host/plant.c host/plant.h
	@mkdir -p $(@D)
	$(ARM_CC) $(BOARD_FLAGS) -Wno-conversion -ffp-contract=off -c -o $@ $<
$(B)/stm32/board_qemu.o: boards/board_qemu.c $(BOARD_HDR) host/plant.h
	@mkdir -p $(@D)
	$(ARM_CC) $(BOARD_FLAGS) -Ihost -c -o $@ $<

qemu: $(B)/qemu.elf
$(B)/qemu.elf: $(STM32_OBJ) $(B)/stm32/plant.o $(B)/stm32/board_qemu.o boards/stm32f4.ld
	$(ARM_CC) $(ARM_LINK) -o $@ $(filter %.o,$^) -lm
	$(ARM_SIZE) $@

nucleo: $(B)/nucleo.elf $(B)/nucleo.bin
$(B)/nucleo.elf: $(STM32_OBJ) $(B)/stm32/board_nucleo.o boards/stm32f4.ld
	$(ARM_CC) $(ARM_LINK) -o $@ $(filter %.o,$^)
	$(ARM_SIZE) $@
$(B)/nucleo.bin: $(B)/nucleo.elf
	$(ARM_OBJCOPY) -O binary $< $@

test: $(B)/host/test_core
	$(B)/host/test_core
$(B)/host/test_core: $(CORE_SRC) $(CORE_HDR) tests/test_core.c
	@mkdir -p $(@D)
	$(CC) $(CFLAGS_HOST) -o $@ $(CORE_SRC) tests/test_core.c

clean:
	rm -rf $(B)
