"""STM32F1-style flash memory: 1 KiB pages, erased to 0xFF, a byte programs only from the erased state."""

from __future__ import annotations

from firmware_bridge.image import FLASH_BASE

PAGE_SIZE = 1024
FLASH_SIZE = 64 * 1024


class FlashError(ValueError):
    """An access the flash controller refuses (out of range, or programming a non-erased byte)."""


class FlashMemory:
    """Main flash at FLASH_BASE; counts erases and writes so tests can check what the host did."""

    def __init__(self, size: int = FLASH_SIZE, base: int = FLASH_BASE) -> None:
        self.base, self.size = base, size
        self.data = bytearray(b"\xff" * size)
        self.erased_pages: set[int] = set()

    def _offset(self, address: int, length: int) -> int:
        off = address - self.base
        if off < 0 or off + length > self.size:
            raise FlashError(
                f"0x{address:08X}+{length}: outside flash 0x{self.base:08X}..0x{self.base + self.size - 1:08X}"
            )
        return off

    def contains(self, address: int, length: int = 1) -> bool:
        return 0 <= address - self.base and address - self.base + length <= self.size

    def read(self, address: int, length: int) -> bytes:
        off = self._offset(address, length)
        return bytes(self.data[off : off + length])

    def write(self, address: int, payload: bytes) -> None:
        off = self._offset(address, len(payload))
        old = self.data[off : off + len(payload)]
        if any(o != 0xFF and o != n for o, n in zip(old, payload, strict=True)):
            raise FlashError(f"0x{address:08X}: programming a byte that is not erased")
        self.data[off : off + len(payload)] = payload

    def erase_pages(self, pages: list[int]) -> None:
        for p in pages:
            if not 0 <= p < self.size // PAGE_SIZE:
                raise FlashError(f"page {p}: expected 0..{self.size // PAGE_SIZE - 1}")
        for p in pages:
            self.data[p * PAGE_SIZE : (p + 1) * PAGE_SIZE] = b"\xff" * PAGE_SIZE
            self.erased_pages.add(p)

    def mass_erase(self) -> None:
        self.erase_pages(list(range(self.size // PAGE_SIZE)))

    def program_image(self, address: int, image: bytes) -> None:
        """Factory programming: erase the pages the image covers, then write it."""
        first = (address - self.base) // PAGE_SIZE
        last = (address - self.base + len(image) - 1) // PAGE_SIZE
        self.erase_pages(list(range(first, last + 1)))
        self.write(address, image)
