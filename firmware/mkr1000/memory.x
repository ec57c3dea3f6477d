/* SAMD21G18A on the MKR1000: 256 KiB flash, of which the first 8 KiB hold the
   SAM-BA bootloader, and 32 KiB RAM. The last 8 bytes of RAM are left out (the
   stack stays 8-byte aligned below them): the word at 0x20007FFC is where the
   1200-baud touch leaves the bootloader's double-tap magic across the reset. */
MEMORY
{
  FLASH (rx) : ORIGIN = 0x00000000 + 8K, LENGTH = 256K - 8K
  RAM (xrw)  : ORIGIN = 0x20000000, LENGTH = 32K - 8
}
