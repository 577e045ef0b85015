"""Flashing: stm32loader over a pty (also from another process), AN3154 on CAN, verify failures, images."""

from __future__ import annotations

import itertools
import os
import re
import signal
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest
import serial
from fw_helpers import emulated_bus, until
from hypothesis import given, settings
from hypothesis import strategies as st
from stm32loader.bootloader import Stm32Bootloader

from firmware_bridge.emulator.an3154 import An3154
from firmware_bridge.emulator.an3155 import ACK, NACK, An3155
from firmware_bridge.emulator.device import Device
from firmware_bridge.emulator.flash import FlashMemory
from firmware_bridge.emulator.links import CanEmulator, UartPtyEmulator
from firmware_bridge.flash import (
    FlashError,
    FlashResult,
    check_image,
    check_part,
    first_mismatch,
    request_bootloader,
    verify_failed,
    wait_version,
)
from firmware_bridge.flash.can import An3154Host, flash_can
from firmware_bridge.flash.uart import BootloaderPort, bootloader_port, flash_uart, has_modem_lines
from firmware_bridge.image import (
    DESCRIPTOR_OFFSET,
    FLASH_BASE,
    MAX_IMAGE,
    Descriptor,
    ImageError,
    build_image,
    load_image,
    read_descriptor,
)
from firmware_bridge.protocol import PROTO_MAJOR, PROTOCOL_HASH, Frame, choice, encode
from firmware_bridge.transport import Transport, open_transport, parse_url

IMAGE = build_image((2, 5, 7), size=3000)


def test_uart_flash_through_stm32loader_on_a_pty() -> None:
    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    try:
        result = flash_uart(emu.path, FLASH_BASE, IMAGE, 1)
        dev = emu.devices[0]
        assert dev.flash.read(FLASH_BASE, len(IMAGE)) == IMAGE
        assert dev.flash.erased_pages >= {0, 1, 2}
        assert dev.mode == "app" and dev.firmware.fw_version == (2, 5, 7)
        assert (result.version["FwMajor"], result.version["FwMinor"], result.version["FwPatch"]) == (2, 5, 7)
    finally:
        emu.stop()


def test_uart_flash_erases_a_large_image_at_a_real_f103s_page_erase_time(monkeypatch) -> None:
    """40 ms a page (F103's datasheet maximum): all 40 pages in one Erase outlasted stm32loader's 1 s wait."""
    from firmware_bridge.emulator.flash import FlashMemory

    real_erase = FlashMemory.erase_pages
    monkeypatch.setattr(
        FlashMemory, "erase_pages", lambda self, pages: (time.sleep(0.04 * len(pages)), real_erase(self, pages))[1]
    )
    image = build_image((2, 6, 0), 40 * 1024)
    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    try:
        result = flash_uart(emu.path, FLASH_BASE, image, 1)
        assert emu.devices[0].flash.read(FLASH_BASE, len(image)) == image
        assert result.pages == tuple(range(40)) and emu.devices[0].firmware.fw_version == (2, 6, 0)
    finally:
        emu.stop()


def test_can_flash_with_the_an3154_host() -> None:
    with emulated_bus((2,)) as (url, emu):
        result = flash_can(url, FLASH_BASE, IMAGE, 2)
        two = emu.devices[0]
        assert two.flash.read(FLASH_BASE, len(IMAGE)) == IMAGE and two.firmware.fw_version == (2, 5, 7)
        assert result.pages == (0, 1), "an F105/F107's 2 KiB pages, the CAN emulator's default part (0x418)"


@pytest.mark.parametrize(("link", "pages"), [("can", 35), ("uart", 70)])  # 0x418's 2 KiB pages, 0x410's 1 KiB
def test_an_image_beyond_the_devices_flash_is_refused_before_any_page_is_erased(link: str, pages: int) -> None:
    """Erased lowest first, a 70 KiB image wiped pages 0-63 of a 64 KiB device before page 64 was refused."""
    from firmware_bridge.emulator.flash import FLASH_SIZE

    image = build_image((2, 6, 1), FLASH_SIZE + 6 * 1024)
    with ExitStack() as stack:
        if link == "can":
            url, emu = stack.enter_context(emulated_bus((1,)))
        else:
            emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
            emu.start()
            stack.callback(emu.stop)
        dev = emu.devices[0]
        before, erased = bytes(dev.flash.data), set(dev.flash.erased_pages)  # the factory image's pages
        with pytest.raises(FlashError, match=rf"pages \d+-{pages - 1}, the last of the image's {pages} .*beyond"
                           r" this device's flash.*Nothing was erased: reset the robot.*runs the"):  # fmt: skip
            flash_can(url, FLASH_BASE, image, 1) if link == "can" else flash_uart(emu.path, FLASH_BASE, image, 1)
        assert dev.flash.erased_pages == erased and bytes(dev.flash.data) == before


@pytest.mark.parametrize(("link", "last"), [("can", 1), ("uart", 3)])  # 20 KiB: 0x418's 2 KiB pages, 0x410's 1 KiB
def test_an_erase_refused_after_later_pages_were_erased_says_the_firmware_is_gone(link: str, last: int) -> None:
    """Only a refusal of the first erase command leaves the firmware whole; one of a later command (here page 0,
    write-protected) comes after the image's last pages were erased, and must not say "Nothing was erased"."""
    from firmware_bridge.emulator.flash import FlashError as Refused

    def protect_page_0(dev: Device) -> None:
        real = dev.flash.erase_pages

        def erase_pages(pages: list[int]) -> None:
            if 0 in pages:
                raise Refused("page 0: write-protected")
            real(pages)

        dev.flash.erase_pages = erase_pages

    with one_robot(link, protect_page_0) as (flash, dev):
        with pytest.raises(FlashError, match=rf"refused to erase pages 0-{last} .*after the image's later pages were"):
            flash(build_image((2, 6, 1), 20 * 1024))
        assert dev.mode == "bootloader"


def test_the_uart_bootloader_port_asks_for_even_parity_first(monkeypatch) -> None:
    """AN3155: the ROM bootloader speaks 8E1; 8N1 is only the fallback for a port that refuses parity (a pty)."""
    from firmware_bridge.flash import uart

    asked: list[dict] = []

    def serial_for_url(url: str, **kwargs):
        asked.append(kwargs)
        return "port"

    monkeypatch.setattr(uart.serial, "serial_for_url", serial_for_url)
    assert uart.open_bootloader_port("/dev/ttyUSB0", 115200) == "port"
    assert asked == [{"baudrate": 115200, "parity": serial.PARITY_EVEN, "timeout": 1.0}]


@contextmanager
def one_robot(
    link: str, prepare: Callable[[Device], None] = lambda dev: None, **device_kw
) -> Iterator[tuple[Callable[[bytes], FlashResult], Device]]:
    """Node 1 alone on an emulated CAN bus or UART pty, `prepare`d before its link runs; yields (flasher, device)."""
    if link == "can":
        with emulated_bus((1,), prepare=lambda devices: prepare(devices[0]), **device_kw) as (url, emu):
            yield (lambda image: flash_can(url, FLASH_BASE, image, 1)), emu.devices[0]
        return
    dev = Device(1, "uart", time.monotonic(), **device_kw)
    prepare(dev)
    emu = UartPtyEmulator(dev)
    emu.start()
    try:
        yield (lambda image: flash_uart(emu.path, FLASH_BASE, image, 1)), dev
    finally:
        emu.stop()


def refused_untouched(flash: Callable[[], FlashResult], dev: Device, match: str) -> None:
    """The flash is refused with `match`, and the device's flash, its data and the pages erased, is as it was."""
    before, erased = bytes(dev.flash.data), set(dev.flash.erased_pages)
    with pytest.raises(FlashError, match=match):
        flash()
    assert dev.flash.erased_pages == erased and bytes(dev.flash.data) == before


@pytest.mark.parametrize("link", ["can", "uart"])
@pytest.mark.parametrize(
    ("product_id", "named"), [(0x430, "STM3210xx XL-density"), (0x413, "STM32F405xx/07xx and STM32F415xx/17xx")]
)
def test_a_part_of_another_page_layout_is_refused_before_any_page_is_erased(link, product_id, named) -> None:
    """An XL-density F1 erases only with Extended Erase, which nothing here tries; an F4's sectors 0-2 are 48 KiB."""
    with one_robot(link, product_id=product_id) as (flash, dev):
        before, erased = bytes(dev.flash.data), set(dev.flash.erased_pages)
        with pytest.raises(FlashError, match=rf"product ID 0x{product_id:03X} \({re.escape(named)} in stm32loader's"
                           r" list\); expected one of 0x410 STM32F1 medium density \(1 KiB pages\), 0x412 STM32F1 low"
                           r" density \(1 KiB pages\), 0x414 STM32F1 high density \(2 KiB pages\), 0x418 STM32F105/107"
                           r" connectivity line \(2 KiB pages\)\..*Nothing was erased: reset the robot"):  # fmt: skip
            flash(IMAGE)
        assert dev.flash.erased_pages == erased and bytes(dev.flash.data) == before
        assert dev.mode == "bootloader", "left in its bootloader, its firmware whole, until reset"


@pytest.mark.parametrize(("link", "product_id"), [("can", 0x418), ("uart", 0x414)])
def test_a_2_kib_page_part_has_exactly_the_pages_under_the_image_erased(link: str, product_id: int) -> None:
    """The F105/F107 is the F1 whose ROM bootloader speaks CAN, a high-density F103 one flashed on UART: both have
    2 KiB pages, so a 5 KiB image erases pages 0-2 whole (6 KiB), and calibration at 32 KiB survives."""
    image = build_image((2, 7, 0), 5 * 1024)

    def keep(dev: Device) -> None:
        dev.flash.write(FLASH_BASE + 5 * 1024 + 512, b"stale, in page 2 past the image")
        dev.flash.write(FLASH_BASE + 6 * 1024, b"first byte of page 3")
        dev.flash.write(FLASH_BASE + 32 * 1024, b"calibration")
        dev.flash.erased_pages.clear()  # the factory image's

    with one_robot(link, keep, product_id=product_id) as (flash, dev):
        beyond = bytes(dev.flash.data[6 * 1024 :])
        result = flash(image)
        assert bytes(dev.flash.data) == image + b"\xff" * (6 * 1024 - len(image)) + beyond
        assert result.pages == (0, 1, 2) and dev.flash.erased_pages == {0, 1, 2}
        assert dev.firmware.fw_version == (2, 7, 0)


def test_an_image_more_pages_than_the_parts_erase_can_name_is_refused_before_any_page_is_erased() -> None:
    """Before Get ID the image may hold 256 pages of 2 KiB; an 0x410's erase names 256 pages of 1 KiB, 256 KiB. On
    CAN no part has 1 KiB pages: an 0x410 is refused there as a part whose ROM bootloader has no CAN."""
    image = IMAGE + bytes(257 * 1024 - len(IMAGE))
    with one_robot("uart") as (flash, dev):
        refused_untouched(lambda: flash(image), dev, r"the image of 263168 bytes is larger than the 262144 bytes \(256"
                          r" pages of 1024\) the erase command can name on this part, 0x410 STM32F1 medium density;.*"
                          r"Nothing was erased")  # fmt: skip


@pytest.mark.parametrize("product_id", [0x410, 0x412, 0x414])
def test_a_part_whose_rom_bootloader_has_no_can_is_refused_on_can_before_any_page_is_erased(product_id: int) -> None:
    """The emulator's CAN node answered Get ID with an F103's 0x410, whose ROM bootloader has USART1 only."""
    with one_robot("can", product_id=product_id) as (flash, dev):
        refused_untouched(lambda: flash(IMAGE), dev, rf"product ID 0x{product_id:03X} \(STM32F1 .*\), whose ROM"
                          r" bootloader listens on USART1 \(AN2606\), not CAN; expected a part whose ROM bootloader"
                          r" speaks CAN \(0x418 STM32F105/107 connectivity line \(2 KiB pages\)\)\..*Nothing was"
                          r" erased")  # fmt: skip


def test_erase_commands_run_from_the_images_last_pages_and_cover_each_page_once() -> None:
    from firmware_bridge.flash import erase_chunks

    for n, chunk in ((1, 8), (8, 8), (9, 8), (70, 16), (256, 8)):
        commands = erase_chunks(tuple(range(n)), chunk)
        assert commands[0][-1] == n - 1 and all(0 < len(c) <= chunk for c in commands)
        assert sorted(p for c in commands for p in c) == list(range(n))


@contextmanager
def bystander(url: str, node: int) -> Iterator[Device]:
    """Another robot on the same virtual bus, on its own link so that it hears everything the bus carries."""
    emu = CanEmulator([Device(node, "can", time.monotonic())], url)
    emu.start()
    try:
        yield emu.devices[0]
    finally:
        emu.stop()


@pytest.mark.parametrize("other", [1, 3, 9])
def test_can_flash_refuses_while_another_node_is_on_the_bus(other: int) -> None:
    with emulated_bus((2,)) as (url, emu), bystander(url, other) as by:
        with pytest.raises(
            FlashError, match=rf"refusing to flash node 2.*node {other} \([^)]*STATUS.*--bootloader-bus"
        ) as refused:
            flash_can(url, FLASH_BASE, IMAGE, 2)
        target = emu.devices[0]
        assert target.mode == "app" and target.firmware.fw_version == (1, 0, 0), "refused before ENTER_BOOTLOADER"
        assert by.firmware.state.name == "IDLE" and int(by.firmware.faults) == 0, "the bystander heard no AN3154"
        assert by.firmware.fw_version == (1, 0, 0)
        assert "was not heard" not in str(refused.value), "node 2 was: the bystander is the problem"


def test_a_flash_of_a_node_not_on_the_bus_suggests_the_node_that_is() -> None:
    """Told only to power the other robots off, the engineer would have powered off the one robot to flash."""
    with emulated_bus((1,)) as (url, emu):
        with pytest.raises(FlashError, match=r"Node 3 itself was not heard: if node 1 is the robot to flash, give its"):
            flash_can(url, FLASH_BASE, IMAGE, 3)
        assert emu.devices[0].mode == "app" and emu.devices[0].firmware.fw_version == (1, 0, 0)


def test_can_flash_refuses_a_node_on_the_bootloader_bus_before_enter_bootloader() -> None:
    """With --bootloader-bus the application bus may be shared; the bootloader bus is checked before anything.

    Node 5's messages are listed as first heard: its boot FW_VERSION comes first when the listening starts early.
    """
    with emulated_bus((2,)) as (url, emu), bystander(url, 5) as by:
        with pytest.raises(FlashError, match=r"before ENTER_BOOTLOADER.*node 5 \([A-Z_, ]*STATUS"):
            flash_can(url, FLASH_BASE, IMAGE, 2, bootloader_url=url)
        assert emu.devices[0].mode == "app", "refused before ENTER_BOOTLOADER: node 2 is not stranded"
        assert by.firmware.state.name == "IDLE" and int(by.firmware.faults) == 0


def test_can_flash_refuses_when_a_node_appears_with_the_target_in_its_bootloader() -> None:
    with emulated_bus((2,)) as (url, emu), ExitStack() as stack:

        def appear() -> None:
            until(lambda: emu.devices[0].mode == "bootloader", within=2.0)
            stack.enter_context(bystander(url, 5))

        watcher = threading.Thread(target=appear)
        watcher.start()
        try:
            with pytest.raises(FlashError, match=r"with node 2 in its bootloader.*node 5 .*power-cycle node 2"):
                flash_can(url, FLASH_BASE, IMAGE, 2, bootloader_url=url)
        finally:
            watcher.join()
        assert emu.devices[0].mode == "bootloader" and emu.devices[0].flash.read(FLASH_BASE, 4) != b"\xff" * 4


@pytest.mark.parametrize("same_link", [False, True])
def test_why_the_flasher_refuses_bootloader_replies_latch_a_bystanders_estop(same_link: bool) -> None:
    """The hazard behind the refusal: AN3154's Get reply on id 0x000 is, to the application, a broadcast ESTOP.

    Devices on one emulator link share a bus too, so the bystander may also sit beside the target.
    """
    with ExitStack() as stack:
        url, emu = stack.enter_context(emulated_bus((2, 1) if same_link else (2,)))
        by = emu.devices[1] if same_link else stack.enter_context(bystander(url, 1))
        raw = stack.enter_context(open_transport(url))
        request_bootloader(raw, 2)
        until(lambda: emu.devices[0].mode == "bootloader")
        assert by.firmware.state.name == "IDLE"
        raw.send(Frame(0x79, b""))  # sync, then Get: what a flasher that ignored the bystander would send
        raw.send(Frame(0x00, b""))
        time.sleep(0.05)
        assert by.firmware.state.name == "ESTOP" and int(by.firmware.faults) & 2


def test_can_flash_refuses_a_node_beside_the_target_on_one_emulator_link() -> None:
    with emulated_bus((2, 1)) as (url, emu):
        with pytest.raises(FlashError, match=r"refusing to flash node 2.*node 1 \([^)]*STATUS"):
            flash_can(url, FLASH_BASE, IMAGE, 2)
        assert [d.firmware.state.name for d in emu.devices] == ["IDLE", "IDLE"]


def test_can_flash_names_a_target_that_refused_to_enter_its_bootloader() -> None:
    with emulated_bus((2,)) as (url, emu):
        with open_transport(url) as raw:
            raw.send(encode("CONTROL", 2, Action=choice("CONTROL", "Action", "ARM")))
        until(lambda: emu.devices[0].firmware.state.name == "ARMED")
        with pytest.raises(FlashError, match=r"node 2 still runs its application .*ENTER_BOOTLOADER.*DISARM"):
            flash_can(url, FLASH_BASE, IMAGE, 2)
        assert emu.devices[0].mode == "app" and emu.devices[0].firmware.fw_version == (1, 0, 0)


class ScriptedBus(Transport):
    """A bus that answers each sent frame with the scripted frames, to inject cross-talk mid-transfer."""

    def __init__(self, script: dict[int, list[Frame]]) -> None:
        self.script = script
        self.inbox: list[Frame] = []

    def send(self, frame: Frame) -> None:
        self.inbox.extend(self.script.get(frame.arbitration_id, [Frame(frame.arbitration_id, bytes([ACK]))]))

    def recv(self, timeout: float | None) -> Frame | None:
        return self.inbox.pop(0) if self.inbox else None

    def close(self) -> None:
        self.inbox.clear()


def test_an3154_host_stops_at_cross_talk_during_the_transfer() -> None:
    status_node1 = Frame(0x41, bytes(8))
    with pytest.raises(FlashError, match=r"reply to sync.*node 1 \(STATUS\)"):
        An3154Host(ScriptedBus({0x79: [status_node1]}), 2, timeout=0.05).sync()
    error_node1 = Frame(0x31, bytes(5))  # node 1's ERROR shares WRITE's id 0x31
    host = An3154Host(ScriptedBus({0x31: [Frame(0x31, bytes([ACK]))], 0x04: [error_node1]}), 2, timeout=0.05)
    with pytest.raises(FlashError, match=r"instead of an ACK to Write data 0x08000000.*node 1 \(ERROR\)"):
        host.write(FLASH_BASE, bytes(16))


def test_an3154_emulator_takes_write_data_only_on_id_0x04() -> None:
    flash = FlashMemory(1024)
    bl = An3154(flash, lambda a: None)
    assert bl.on_frame(Frame(0x79, b"")) == [Frame(0x79, bytes([ACK]))]
    bl.on_frame(Frame(0x43, b"\x00"))
    assert bl.on_frame(Frame(0x31, FLASH_BASE.to_bytes(4, "big") + bytes([7]))) == [Frame(0x31, bytes([ACK]))]
    assert bl.on_frame(Frame(0x41, bytes(8))) == [], "another node's STATUS is not write data"
    assert bl.on_frame(Frame(0x04, bytes(range(8)))) == [Frame(0x31, bytes([ACK])), Frame(0x31, bytes([ACK]))]
    assert flash.read(FLASH_BASE, 8) == bytes(range(8))


def test_an3154_emulator_nacks_a_malformed_or_out_of_flash_command() -> None:
    """AN3154: Read and Write take 4 address bytes and N-1, Go 4 address bytes; a frame of another length, or a
    range outside flash, is NACKed on the command's id and nothing is read, written or started."""
    flash, went = FlashMemory(1024), []
    bl = An3154(flash, went.append)
    nack = {ident: [Frame(ident, bytes([NACK]))] for ident in (0x11, 0x21, 0x31)}
    assert bl.on_frame(Frame(0x79, b"")) == [Frame(0x79, bytes([ACK]))]
    base = FLASH_BASE.to_bytes(4, "big")
    assert bl.on_frame(Frame(0x11, base + bytes([7, 0]))) == nack[0x11]  # 6 bytes
    assert bl.on_frame(Frame(0x11, (FLASH_BASE + len(flash.data) - 4).to_bytes(4, "big") + bytes([7]))) == nack[0x11]
    assert bl.on_frame(Frame(0x31, base + bytes([7, 0]))) == nack[0x31]
    assert bl.on_frame(Frame(0x21, base + b"\x00")) == nack[0x21] and went == []
    assert bytes(flash.data) == b"\xff" * len(flash.data)
    assert bl.on_frame(Frame(0x21, base)) == [Frame(0x21, bytes([ACK]))] and went == [FLASH_BASE]


def test_failed_verify_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    real = FlashMemory.write

    def worn(self, address: int, payload: bytes) -> None:
        if address <= FLASH_BASE + 0x300 < address + len(payload):
            payload = bytearray(payload)
            payload[FLASH_BASE + 0x300 - address] ^= 0x10  # one stuck bit
        real(self, address, bytes(payload))

    monkeypatch.setattr(FlashMemory, "write", worn)
    with emulated_bus((1,)) as (url, emu):
        with pytest.raises(FlashError, match=r"verify failed at 0x08000300.*Run the flash again"):
            flash_can(url, FLASH_BASE, IMAGE, 1)
        assert emu.devices[0].mode == "bootloader", "no Go after a failed verify"


@pytest.mark.parametrize("link", ["can", "uart"])
def test_the_verify_reads_back_the_images_last_byte_too(monkeypatch: pytest.MonkeyPatch, link: str) -> None:
    """docs/bridge.md: every block is read back and compared, the last (here a short one, 3000 = 11 x 256 + 184) too."""
    real = FlashMemory.write
    last = FLASH_BASE + len(IMAGE) - 1

    def worn(self, address: int, payload: bytes) -> None:
        if address <= last < address + len(payload):
            payload = bytearray(payload)
            payload[last - address] ^= 0x01
        real(self, address, bytes(payload))

    monkeypatch.setattr(FlashMemory, "write", worn)
    expected = rf"verify failed at 0x{last:08X}: read 0x{IMAGE[-1] ^ 1:02X}, expected 0x{IMAGE[-1]:02X}"
    if link == "can":
        with emulated_bus((1,)) as (url, emu), pytest.raises(FlashError, match=expected):
            flash_can(url, FLASH_BASE, IMAGE, 1)
        assert emu.devices[0].mode == "bootloader", "no Go after a failed verify"
        return
    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    try:
        with pytest.raises(FlashError, match=expected):
            flash_uart(emu.path, FLASH_BASE, IMAGE, 1)
        assert emu.devices[0].mode == "bootloader", "no Go after a failed verify"
    finally:
        emu.stop()


def test_images_without_descriptor_or_of_another_protocol_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ImageError, match="no valid CSMC descriptor"):
        flash_can("can:virtual:unused", FLASH_BASE, bytes(2048), 1)
    with pytest.raises(ImageError, match="protocol hash 0x00ABCD"):
        flash_can("can:virtual:unused", FLASH_BASE, build_image((1, 0, 0), proto_hash=0xABCD), 1)
    with pytest.raises(ImageError, match="expected a .bin or .hex"):
        (tmp_path / "fw.elf").write_bytes(b"x")
        load_image(tmp_path / "fw.elf")


def test_another_protocol_major_with_the_same_hash_is_refused_before_anything_is_sent() -> None:
    image = bytearray(IMAGE)
    desc = Descriptor(PROTO_MAJOR + 1, 0, (1, 0, 0), PROTOCOL_HASH).pack()
    image[DESCRIPTOR_OFFSET : DESCRIPTOR_OFFSET + len(desc)] = desc
    with pytest.raises(ImageError, match=rf"image speaks protocol {PROTO_MAJOR + 1}.0, this host major version"):
        flash_can("can:virtual:unused", FLASH_BASE, bytes(image), 1)


def _write_hex(path: Path, image: bytes, upper: str | None = None) -> Path:
    """The image as Intel HEX data records of 16 bytes, after an optional type-04 (upper address) record."""
    lines = [] if upper is None else [upper]
    for off in range(0, len(image), 16):
        chunk = image[off : off + 16]
        rec = bytes([len(chunk)]) + off.to_bytes(2, "big") + b"\x00" + chunk
        lines.append(":" + (rec + bytes([(-sum(rec)) & 0xFF])).hex().upper())
    path.write_text("\n".join([*lines, ":00000001FF"]) + "\n")
    return path


def test_an_image_off_the_flash_base_or_beyond_the_erase_commands_is_refused(tmp_path: Path) -> None:
    address, data = load_image(_write_hex(tmp_path / "fw.hex", IMAGE))  # no type-04 record: it lands at 0
    with emulated_bus((1,)) as (url, emu):
        with pytest.raises(ImageError, match=r"image starts at 0x00000000; expected 0x08000000, the start of flash"):
            flash_can(url, address, data, 1)
        with pytest.raises(ImageError, match=r"image of 525312 bytes; expected at most 524288 \(256 pages of 2048"):
            flash_can(url, FLASH_BASE, IMAGE + bytes(513 * 1024 - len(IMAGE)), 1)
        mode = emu.devices[0].mode
    assert mode == "app", "refused before ENTER_BOOTLOADER"


def test_intel_hex_loads_like_the_bin(tmp_path: Path) -> None:
    assert load_image(_write_hex(tmp_path / "fw.hex", IMAGE, ":020000040800F2")) == (FLASH_BASE, IMAGE)
    (tmp_path / "bad.hex").write_text(":0400000001020304FF\n")
    with pytest.raises(ImageError, match="bad.hex:1: bad record length or checksum"):
        load_image(tmp_path / "bad.hex")


def test_a_hex_cut_short_at_a_line_is_refused_naming_the_file(tmp_path: Path) -> None:
    whole = _write_hex(tmp_path / "fw.hex", IMAGE, ":020000040800F2").read_text().splitlines()
    (tmp_path / "cut.hex").write_text("\n".join(whole[:100]) + "\n")
    with pytest.raises(ImageError, match=r"cut.hex: no end-of-file record \(type 01"):
        load_image(tmp_path / "cut.hex")


def test_a_non_ascii_hex_is_refused_naming_the_file_and_line(tmp_path: Path) -> None:
    (tmp_path / "latin.hex").write_bytes(b":00000001FF\n\xe9\n")
    with pytest.raises(ImageError, match=r"latin.hex:2: byte 0xE9 is not ASCII; expected an Intel HEX text file"):
        load_image(tmp_path / "latin.hex")


@pytest.mark.timeout(10)
def test_a_sparse_hex_is_refused_by_its_span_before_the_gap_is_filled(tmp_path: Path) -> None:
    path = _write_hex(tmp_path / "sparse.hex", IMAGE, ":020000040800F2")
    lines = path.read_text().splitlines()
    lines[-1:-1] = [":02000004FFFFFC", ":0100000000FF"]  # one byte at 0xFFFF0000
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ImageError, match=r"sparse.hex: data records span 0x08000000..0xFFFF0000 .*at most 524288"):
        load_image(path)


def _hex_record(kind: int, address: int, payload: bytes) -> str:
    """One Intel HEX record with its checksum (two's complement of the byte sum)."""
    rec = bytes([len(payload)]) + address.to_bytes(2, "big") + bytes([kind]) + payload
    return ":" + (rec + bytes([(-sum(rec)) & 0xFF])).hex().upper()


@settings(max_examples=50, deadline=None)
@given(fields=st.lists(st.integers(0, 255), min_size=5, max_size=5), proto_hash=st.integers(0, 0xFFFFFF))
def test_a_descriptor_laid_out_as_protocol_md_says_reads_back(fields: list[int], proto_hash: int) -> None:
    """The descriptor table of protocol.md, packed by hand (magic, five bytes, hash LE, CRC-32 LE), is what is read."""
    body = b"CSMC" + bytes(fields) + proto_hash.to_bytes(3, "little")
    block = body + zlib.crc32(body).to_bytes(4, "little")
    image = bytes(DESCRIPTOR_OFFSET) + block
    expected = Descriptor(fields[0], fields[1], (fields[2], fields[3], fields[4]), proto_hash)
    assert read_descriptor(image) == expected
    assert expected.pack() == block


@settings(max_examples=50, deadline=None)
@given(index=st.integers(0, 15), flip=st.integers(1, 255))
def test_a_descriptor_with_any_byte_changed_is_no_descriptor(index: int, flip: int) -> None:
    """A corrupt descriptor is refused: the CRC-32 catches any one changed byte of the 16."""
    image = bytearray(IMAGE)
    image[DESCRIPTOR_OFFSET + index] ^= flip
    assert read_descriptor(bytes(image)) is None


def test_a_descriptor_without_the_csmc_magic_is_no_descriptor_even_with_its_crc_right() -> None:
    """The magic is checked on its own: a block whose CRC matches but starts with another word is no descriptor."""
    body = b"CSMX" + bytes([PROTO_MAJOR, 0, 1, 0, 0]) + PROTOCOL_HASH.to_bytes(3, "little")
    image = bytes(DESCRIPTOR_OFFSET) + body + zlib.crc32(body).to_bytes(4, "little")
    assert read_descriptor(image) is None


def test_a_hex_record_whose_byte_count_disagrees_with_its_data_is_refused(tmp_path: Path) -> None:
    """A record's byte count must match its data, even when the checksum is right for the bytes given."""
    rec = bytes([2, 0, 0, 0, 1, 2, 3])  # says 2 data bytes, carries 3
    line = ":" + (rec + bytes([(-sum(rec)) & 0xFF])).hex().upper()
    (tmp_path / "count.hex").write_text(f":020000040800F2\n{line}\n:00000001FF\n")
    with pytest.raises(ImageError, match=r"count.hex:2: bad record length or checksum"):
        load_image(tmp_path / "count.hex")


def test_a_hex_extended_segment_address_is_the_segment_times_16(tmp_path: Path) -> None:
    """Intel HEX type 02 gives a segment base of 16 x its value (type 04 gives 65536 x)."""
    path = tmp_path / "segment.hex"
    path.write_text("\n".join([_hex_record(2, 0, b"\x12\x34"), _hex_record(0, 0x10, b"\xaa\xbb"), ":00000001FF"]))
    assert load_image(path) == (0x12340 + 0x10, b"\xaa\xbb")


def test_a_hex_spanning_exactly_the_largest_image_loads_with_its_gap_erased(tmp_path: Path) -> None:
    """MAX_IMAGE bytes are allowed, one more is not; a gap reads as erased flash (0xFF), as a linker leaves it."""

    def write(last: int) -> Path:
        upper = _hex_record(4, 0, (0x0800 + (last >> 16)).to_bytes(2, "big"))
        lines = [":020000040800F2", _hex_record(0, 0, b"\x01"), upper, _hex_record(0, last & 0xFFFF, b"\x02")]
        (path := tmp_path / "span.hex").write_text("\n".join([*lines, ":00000001FF"]))
        return path

    address, data = load_image(write(MAX_IMAGE - 1))
    assert (address, len(data), data[0], data[-1]) == (FLASH_BASE, MAX_IMAGE, 1, 2)
    assert set(data[1:-1]) == {0xFF}
    with pytest.raises(ImageError, match=rf"\({MAX_IMAGE + 1} bytes\); expected one image of at most {MAX_IMAGE}"):
        load_image(write(MAX_IMAGE))


def test_an_upper_case_suffix_is_the_same_format(tmp_path: Path) -> None:
    """FW.HEX and FW.BIN, as Windows tools name them, load as .hex and .bin do."""
    assert load_image(_write_hex(tmp_path / "FW.HEX", IMAGE, ":020000040800F2")) == (FLASH_BASE, IMAGE)
    (tmp_path / "FW.BIN").write_bytes(IMAGE)
    assert load_image(tmp_path / "FW.BIN") == (FLASH_BASE, IMAGE)


def test_a_hex_ends_at_its_end_of_file_record(tmp_path: Path) -> None:
    """Intel HEX's EOF record is the last: records after it are not part of the image."""
    path = tmp_path / "after.hex"
    path.write_text(
        "\n".join([":020000040800F2", _hex_record(0, 0, b"\x01"), ":00000001FF", _hex_record(0, 1, b"\x02")])
    )
    assert load_image(path) == (FLASH_BASE, b"\x01")


def test_an_image_of_exactly_what_the_erase_commands_name_is_flashed_and_one_byte_more_is_not() -> None:
    """256 pages of the part's page size are allowed, to the byte: before Get ID (2 KiB pages, 512 KiB) and after."""
    whole = build_image((1, 0, 0), size=MAX_IMAGE)
    assert check_image(FLASH_BASE, whole).fw_version == (1, 0, 0)
    with pytest.raises(ImageError, match=rf"image of {MAX_IMAGE + 1} bytes; expected at most {MAX_IMAGE}"):
        check_image(FLASH_BASE, whole + b"\xff")
    for product_id, interface, page in ((0x418, "CAN", 2048), (0x410, "USART", 1024)):
        assert check_part(product_id, 256 * page, interface).page_size == page
        with pytest.raises(FlashError, match=rf"image of {256 * page + 1} bytes is larger than the {256 * page} bytes"):
            check_part(product_id, 256 * page + 1, interface)


def test_a_read_back_cut_short_is_a_verify_failure_at_the_first_missing_byte() -> None:
    """A block read back shorter than written fails the verify (exit 1) where its bytes end, never a crash."""
    assert first_mismatch(b"\x01\x02", b"\x01\x02\x03") == 2
    assert first_mismatch(b"\x01\x02\x03", b"\x01\x02\x03") is None
    error = verify_failed(FLASH_BASE, 2, b"\x01\x02", b"\x01\x02\x03")
    assert str(error).startswith("verify failed at 0x08000002: read nothing, expected 0x03.")


class _Answers(Transport):
    """A bus on which the given frames arrive, one per recv, and then nothing."""

    def __init__(self, frames: list[Frame]) -> None:
        self.url = parse_url("can:virtual:answers")
        self.frames = list(frames)

    def send(self, frame: Frame) -> None:
        pass

    def recv(self, timeout: float | None) -> Frame | None:
        if self.frames:
            return self.frames.pop(0)
        time.sleep(min(timeout or 0.0, 0.01))
        return None

    def close(self) -> None:
        pass


def test_after_go_only_the_targets_fw_version_with_the_images_version_and_hash_counts() -> None:
    """The flash is done when the node flashed reports the image's version and protocol hash: another node's answer,
    or one with another hash (an old image of the same version number), is not the new image running, and the error
    tells them apart by the hash (it said "reports firmware 2.5.7, expected 2.5.7")."""
    desc = read_descriptor(IMAGE)
    version = {"ProtoMajor": PROTO_MAJOR, "ProtoMinor": 0, "FwMajor": 2, "FwMinor": 5, "FwPatch": 7}
    right = encode("FW_VERSION", 1, **version, ProtoHash=PROTOCOL_HASH)
    assert wait_version(_Answers([right]), 1, desc, timeout=0.3)["FwMinor"] == 5
    with pytest.raises(FlashError, match="node 1 sent no FW_VERSION within"):
        wait_version(_Answers([encode("FW_VERSION", 2, **version, ProtoHash=PROTOCOL_HASH)]), 1, desc, timeout=0.3)
    said = (
        rf"reports firmware 2.5.7 \(protocol hash 0x{PROTOCOL_HASH ^ 1:06X}\), expected 2.5.7 \(0x{PROTOCOL_HASH:06X}\)"
    )
    with pytest.raises(FlashError, match=said):
        wait_version(_Answers([encode("FW_VERSION", 1, **version, ProtoHash=PROTOCOL_HASH ^ 1)]), 1, desc, timeout=0.3)


def test_pty_has_no_modem_lines_so_reset_and_boot0_are_no_ops() -> None:
    master, slave = os.openpty()
    try:
        port = serial.Serial(os.ttyname(slave), timeout=0.1)
        assert not has_modem_lines(port)
        conn = bootloader_port(port, "dtr", "rts")
        assert type(conn) is BootloaderPort and not hasattr(conn, "enable_reset")
        with pytest.raises(ValueError, match="both 'dtr'"):
            bootloader_port(port, "dtr", "dtr")
        port.close()
    finally:
        os.close(master)
        os.close(slave)


def test_an3155_nacks_bad_checksums_and_unknown_commands() -> None:
    bl = An3155(FlashMemory(1024), lambda a: None)
    assert bl.feed(b"\x55") == b"" and bl.feed(b"\x7f") == bytes([ACK])
    assert bl.feed(bytes([0x31, 0x00])) == bytes([NACK])  # complement wrong
    assert bl.feed(bytes([0x99, 0x66])) == bytes([NACK])  # unknown command
    assert bl.feed(bytes([0x11, 0xEE])) == bytes([ACK])
    assert bl.feed(bytes([0x08, 0, 0, 0, 0x00])) == bytes([NACK])  # address checksum wrong


def test_an3155_nacks_a_bad_checksum_or_complement_in_each_commands_payload() -> None:
    """AN3155: Write Memory's data and Erase's page list end in the XOR of N-1 and the bytes, Read's count comes with
    its complement, and an address must be in flash; each wrong one is NACKed and the flash left as it was."""
    flash = FlashMemory(1024)
    bl = An3155(flash, lambda a: None)
    base = FLASH_BASE.to_bytes(4, "big") + bytes([0x08])  # 08 00 00 00, XOR 0x08
    assert bl.feed(b"\x7f") == bytes([ACK])
    assert bl.feed(bytes([0x31, 0xCE])) == bytes([ACK]) and bl.feed(base) == bytes([ACK])
    assert bl.feed(bytes([3, 1, 2, 3, 4, 3 ^ 1 ^ 2 ^ 3 ^ 4 ^ 0xFF])) == bytes([NACK])  # Write data checksum
    assert bl.feed(bytes([0x43, 0xBC])) == bytes([ACK])
    assert bl.feed(bytes([0, 0, 0x01])) == bytes([NACK])  # Erase of page 0: checksum 0 ^ 0 = 0, not 1
    assert bl.feed(bytes([0x11, 0xEE])) == bytes([ACK]) and bl.feed(base) == bytes([ACK])
    assert bl.feed(bytes([0x0F, 0x0F])) == bytes([NACK])  # Read count without its complement (0xF0)
    assert bl.feed(bytes([0x11, 0xEE])) == bytes([ACK])
    assert bl.feed(bytes([0x20, 0, 0, 0, 0x20])) == bytes([NACK])  # 0x20000000: RAM, not flash
    assert flash.erased_pages == set() and bytes(flash.data) == b"\xff" * len(flash.data)
    assert bl.feed(bytes([0x11, 0xEE])) == bytes([ACK]) and bl.feed(base) == bytes([ACK])
    assert bl.feed(bytes([0x03, 0xFC])) == bytes([ACK]) + b"\xff" * 4, "the session goes on after each NACK"


def test_another_process_flashes_the_emulator_pty_with_stm32loader(tmp_path: Path) -> None:
    """The supported third-party path: stm32loader's Stm32Bootloader over pyserial, reset/boot0 no-ops."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_bridge.cli", "emulate", "--uart", "pty", "--node", "1", "--blank",
         "--duration", "30"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert line.startswith("uart /dev/"), line
        path = line.split()[1]
        port = serial.Serial(path, timeout=1.0)
        bl = Stm32Bootloader(BootloaderPort(port), device_family="F1", verbosity=0)
        bl.reset_from_system_memory()
        assert bl.get_id() == 0x410
        bl.erase_memory([0, 1, 2])
        bl.write_memory_data(FLASH_BASE, IMAGE)
        assert bytes(bl.read_memory_data(FLASH_BASE, len(IMAGE))) == IMAGE
        bl.go(FLASH_BASE)
        port.close()
        from firmware_bridge.flash import wait_version
        from firmware_bridge.image import read_descriptor
        from firmware_bridge.transport import open_transport

        with open_transport(f"uart:{path}") as app:
            ver = wait_version(app, 1, read_descriptor(IMAGE))
        assert (ver["FwMajor"], ver["FwMinor"], ver["FwPatch"]) == (2, 5, 7)
    finally:
        proc.terminate()
        proc.wait(5)


def test_can_flash_reopens_a_separate_bootloader_bus() -> None:
    with emulated_bus((1,)) as (url, emu):
        result = flash_can(url, FLASH_BASE, IMAGE, 1, bootloader_url=url)
        assert emu.devices[0].firmware.fw_version == (2, 5, 7) and result.version["FwPatch"] == 7


def strand(url: str, emu: CanEmulator, node: int) -> Device:
    """Leave `node` in its ROM bootloader, as a flash refused after ENTER_BOOTLOADER does."""
    dev = next(d for d in emu.devices if d.node == node)
    with open_transport(url) as raw:
        request_bootloader(raw, node)
    assert until(lambda: dev.mode == "bootloader")
    return dev


@pytest.mark.parametrize("separate_bootloader_bus", [False, True])
def test_can_flash_never_programs_a_bootloader_it_did_not_enter(separate_bootloader_bus: bool) -> None:
    """AN3154 replies carry no node number: node 3 left in its bootloader would take node 4's image."""
    with emulated_bus((3, 4)) as (url, emu):
        three = strand(url, emu, 3)
        with pytest.raises(FlashError, match=r"refusing to flash node 4.*a ROM bootloader already answers.*"
                           r"no node number.*--in-bootloader"):  # fmt: skip
            flash_can(url, FLASH_BASE, IMAGE, 4, bootloader_url=url if separate_bootloader_bus else None)
        four = emu.devices[1]
        assert four.mode == "app" and four.firmware.fw_version == (1, 0, 0), "nothing was sent to node 4"
        assert three.mode == "bootloader" and read_descriptor(three.flash.read(FLASH_BASE, 4096)).fw_version == (
            1, 0, 0,
        ), "node 3 kept its image"  # fmt: skip


def test_can_flash_sends_nothing_to_a_node_number_nobody_answers() -> None:
    with emulated_bus((3,)) as (url, emu):
        strand(url, emu, 3)
        with pytest.raises(FlashError, match=r"node 4 was not heard on .*nothing was sent.*if node 4 itself waits"):
            flash_can(url, FLASH_BASE, IMAGE, 4)
        assert read_descriptor(emu.devices[0].flash.read(FLASH_BASE, 4096)).fw_version == (1, 0, 0)


@pytest.mark.parametrize("blank", [False, True])
def test_can_flash_in_bootloader_programs_the_node_waiting_there(blank: bool) -> None:
    with emulated_bus((3,), fw_version=None if blank else (1, 0, 0)) as (url, emu):
        if not blank:
            strand(url, emu, 3)
        result = flash_can(url, FLASH_BASE, IMAGE, 3, in_bootloader=True)
        assert emu.devices[0].firmware.fw_version == (2, 5, 7) and result.version["FwPatch"] == 7


@pytest.mark.parametrize("link", ["can", "uart"])
@pytest.mark.parametrize("refusal", ["part", "too big"])
def test_a_refusal_before_any_erase_of_a_blank_node_does_not_promise_it_firmware(link: str, refusal: str) -> None:
    """A blank node flashed where it waits (--in-bootloader on CAN, a silent port on UART) was told "reset the robot
    ... and it runs the firmware it had": it has none."""
    from firmware_bridge.emulator.flash import FLASH_SIZE

    image = build_image((2, 6, 1), FLASH_SIZE + 6 * 1024) if refusal == "too big" else IMAGE
    kw = {"product_id": 0x413} if refusal == "part" else {}
    with ExitStack() as stack:
        if link == "can":
            url, emu = stack.enter_context(emulated_bus((1,), fw_version=None, **kw))
        else:
            emu = UartPtyEmulator(Device(1, "uart", time.monotonic(), fw_version=None, **kw))
            emu.start()
            stack.callback(emu.stop)
        dev = emu.devices[0]
        seen = {"can": "it was found waiting in its ROM bootloader", "uart": "no application was heard on the port"}
        kept = rf"Nothing was erased: the node's flash is as it was, but {seen[link]}, so it may be blank \(or left in"
        with pytest.raises(
            FlashError, match=kept + r" its bootloader by a failed flash\) and have no firmware to run"
        ) as refused:
            if link == "can":
                flash_can(url, FLASH_BASE, image, 1, in_bootloader=True)
            else:
                flash_uart(emu.path, FLASH_BASE, image, 1)
        assert "runs the firmware it had" not in str(refused.value) and dev.flash.erased_pages == set()


def test_can_flash_in_bootloader_refuses_when_the_node_runs_its_application() -> None:
    with emulated_bus((3,)) as (url, emu):
        with pytest.raises(FlashError, match=r"--in-bootloader: node 3 runs its application \(\w+ seen"):
            flash_can(url, FLASH_BASE, IMAGE, 3, in_bootloader=True)
        assert emu.devices[0].mode == "app"
    with emulated_bus((), tag="empty") as (url, _):
        with pytest.raises(FlashError, match=r"no ROM bootloader answered the sync .*--in-bootloader expects node 3"):
            flash_can(url, FLASH_BASE, IMAGE, 3, in_bootloader=True)


def test_flash_cli_opens_the_bootloader_bus_before_enter_bootloader(tmp_path: Path, capsys) -> None:
    from firmware_bridge.cli import main

    fw = tmp_path / "fw.bin"
    fw.write_bytes(IMAGE)
    with emulated_bus((3,)) as (url, emu):
        for bus, expected, code in (
            ("garbage", "--bootloader-bus 'garbage': expected a CAN bus URL", 2),
            ("slcan:/nonexistent/tty?sleep_after_open=0", "cannot open CAN interface 'slcan'", 1),
        ):
            assert main(["flash", "--can", url, str(fw), "--node", "3", "--bootloader-bus", bus]) == code
            assert expected in capsys.readouterr().err
            assert emu.devices[0].mode == "app", f"--bootloader-bus {bus}: node 3 was sent to its bootloader"


@pytest.mark.parametrize(
    ("link", "option", "expected"),
    [
        (["--uart", "/dev/null"], ["--in-bootloader"], "--in-bootloader: expected only with --can"),
        (["--uart", "/dev/null"], ["--bootloader-bus", "virtual:x"], "--bootloader-bus: expected only with --can"),
        (["--can", "virtual:x"], ["--reset", "dtr", "--boot0", "rts"], "--reset, --boot0: expected only with --uart"),
    ],
)
def test_flash_refuses_the_other_links_options(tmp_path: Path, capsys, link, option, expected) -> None:
    from firmware_bridge.cli import main

    fw = tmp_path / "fw.bin"
    fw.write_bytes(IMAGE)
    assert main(["flash", *link, str(fw), *option]) == 2
    assert expected in capsys.readouterr().err


def test_uart_flash_of_another_node_number_names_the_robots_own() -> None:
    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    try:
        with pytest.raises(FlashError, match=r"the robot there is node 1, not node 2; nothing was sent.*--node"):
            flash_uart(emu.path, FLASH_BASE, IMAGE, 2)
        assert emu.devices[0].mode == "app" and emu.devices[0].firmware.fw_version == (1, 0, 0)
    finally:
        emu.stop()


def test_uart_flash_sends_a_bootloader_waiting_there_nothing_before_its_sync() -> None:
    """ENTER_BOOTLOADER went to a robot not heard, so a ROM bootloader waiting there (blank, or after a failed flash)
    heard 0x00 and an application frame before the 0x7F sync; a real one takes its baud rate from the first byte."""
    device = Device(1, "uart", time.monotonic(), fw_version=None)
    heard, real = bytearray(), device.on_bytes

    def on_bytes(data: bytes, now: float) -> bytes:
        heard.extend(data)
        return real(data, now)

    device.on_bytes = on_bytes
    emu = UartPtyEmulator(device)
    emu.start()
    try:
        result = flash_uart(emu.path, FLASH_BASE, IMAGE, 1)
    finally:
        emu.stop()
    assert heard[:1] == b"\x7f", f"the bootloader heard {heard[:12].hex(' ')} first"
    assert (result.version["FwMajor"], result.version["FwMinor"], result.version["FwPatch"]) == (2, 5, 7)


def test_uart_flash_leaves_a_robot_it_does_not_hear_in_its_application() -> None:
    """As on CAN, ENTER_BOOTLOADER goes only to an application heard: one whose TX is off the wire was sent into a
    bootloader nobody could hear either, and stayed there until power-cycled."""
    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.pty.write = lambda data, patience=0.05: None  # nothing the robot sends reaches the host
    emu.start()
    try:
        with pytest.raises(FlashError, match="no application was heard on the port either, so none was sent ENTER_BOO"):
            flash_uart(emu.path, FLASH_BASE, IMAGE, 1)
        mode, version = emu.devices[0].mode, emu.devices[0].firmware.fw_version
    finally:
        emu.stop()
    assert (mode, version) == ("app", (1, 0, 0)), "the robot runs the firmware it had"


def test_uart_flash_with_wired_lines_talks_to_the_application_with_them_at_run_levels(monkeypatch) -> None:
    """The links before ENTER_BOOTLOADER and after Go opened with pyserial's defaults, which hold such a board in
    reset: after a good flash, "no FW_VERSION within 3 s after Go"."""
    import firmware_bridge.flash.uart as flash_uart_mod

    real_open, opened = flash_uart_mod.open_transport, []
    monkeypatch.setattr(flash_uart_mod, "open_transport", lambda url: (opened.append(url), real_open(url))[1])
    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    try:
        flash_uart(emu.path, FLASH_BASE, IMAGE, 1, "dtr", "rts")  # a pty: the lines themselves are no-ops
    finally:
        emu.stop()
    assert opened == [f"uart:{emu.path}?reset=dtr&boot0=rts"] * 2


@pytest.mark.parametrize(("reset", "boot0"), [("dtr", None), (None, "rts")])
def test_uart_flash_refuses_one_modem_line_without_the_other(reset, boot0) -> None:
    with pytest.raises(ValueError, match=r"without --(boot0|reset): expected both .* or neither"):
        flash_uart("/dev/null-never-opened", FLASH_BASE, IMAGE, 1, reset, boot0)


@pytest.mark.parametrize("answers_resync", [True, False])
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_an_interrupted_can_flash_stops_between_commands_and_recovers_as_it_says(
    tmp_path: Path, capsys, monkeypatch, signum: int, code: int, answers_resync: bool
) -> None:
    """Cut inside a Write Memory, the ROM waited for the rest of its data and answered no sync: only a power cycle
    (which left it in its bootloader) helped. Whether a synced AN3154 answers a second sync is not documented."""
    from firmware_bridge.cli import main

    image = build_image((2, 6, 2), 20 * 1024)
    fw = tmp_path / "big.bin"
    fw.write_bytes(image)
    monkeypatch.setattr(An3154, "answers_resync", answers_resync)
    data_frames = itertools.count(1)
    real_on_frame = An3154.on_frame

    def on_frame(self: An3154, frame: Frame) -> list[Frame]:
        if frame.arbitration_id == 0x04 and next(data_frames) == 100:  # inside block 4's Write Memory (32 a block)
            os.kill(os.getpid(), signum)
        return real_on_frame(self, frame)

    monkeypatch.setattr(An3154, "on_frame", on_frame)
    with emulated_bus((3,)) as (url, emu):
        assert main(["flash", "--can", url, str(fw), "--node", "3"]) == code
        err = capsys.readouterr().err
        assert re.fullmatch(
            r"fwbridge flash: interrupted \((Ctrl-C|SIGTERM)\) between two bootloader commands, after erasing pages"
            r" 0-\d+ \(1024 of 20480 bytes written\): node 3 has no whole firmware and waits in its ROM bootloader\."
            r" To recover, run the same `fwbridge flash` with --in-bootloader added .*\n",
            err,
        ), err
        dev = emu.devices[0]
        assert dev.mode == "bootloader" and dev.flash.read(FLASH_BASE, 1024) == image[:1024], "block 4 written whole"
        assert main(["flash", "--can", url, str(fw), "--node", "3", "--in-bootloader"]) == 0, capsys.readouterr().err
        assert dev.mode == "app" and dev.firmware.fw_version == (2, 6, 2)


def test_a_can_flash_interrupted_during_go_says_the_node_runs_its_new_firmware(tmp_path: Path, capsys, monkeypatch):
    """An interrupt held over Go fires as the command ends: the message must see the Go acknowledged (it said the
    node waited in its bootloader, and the advised --in-bootloader then failed against the running application)."""
    from firmware_bridge.cli import main
    from firmware_bridge.emulator.an3154 import GO

    image = build_image((2, 6, 2), 4 * 1024)
    fw = tmp_path / "fw.bin"
    fw.write_bytes(image)
    real_on_frame = An3154.on_frame

    def on_frame(self: An3154, frame: Frame) -> list[Frame]:
        if frame.arbitration_id == GO:
            os.kill(os.getpid(), signal.SIGINT)
        return real_on_frame(self, frame)

    monkeypatch.setattr(An3154, "on_frame", on_frame)
    with emulated_bus((3,)) as (url, emu):
        assert main(["flash", "--can", url, str(fw), "--node", "3"]) == 130
        err = capsys.readouterr().err
        assert "after the image was written, verified and started (Go): node 3 runs it" in err, err
        assert "--in-bootloader" not in err
        dev = emu.devices[0]
        assert until(lambda: dev.mode == "app") and dev.firmware.fw_version == (2, 6, 2)
