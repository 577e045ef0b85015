"""A Python model of the STM32 wheel controller: firmware, motors, IMU, ROM bootloader, flash."""
