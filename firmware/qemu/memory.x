/* The emulated BBC micro:bit (qemu-system-arm -M microbit): an nRF51822 with 256 KiB
   of flash at 0 and 16 KiB of RAM at 0x20000000 (QEMU's nrf51 defaults). */
MEMORY
{
  FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 256K
  RAM (xrw)  : ORIGIN = 0x20000000, LENGTH = 16K
}
