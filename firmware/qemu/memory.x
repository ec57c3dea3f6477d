/* The emulated BBC micro:bit (qemu-system-arm -M microbit): an nRF51822 with 256 KiB
   of flash at 0 and RAM at 0x20000000, given the MKR1000's 32 KiB (QEMU's nrf51
   default is 16 KiB; every qemu command line here sets
   -global nrf51-soc.sram-size=32768), so that the stack has the board's room. */
MEMORY
{
  FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 256K
  RAM (xrw)  : ORIGIN = 0x20000000, LENGTH = 32K
}
