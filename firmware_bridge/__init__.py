"""STM32 wheel protocol over CAN and UART, emulator, flashing, and the bridge backend."""
