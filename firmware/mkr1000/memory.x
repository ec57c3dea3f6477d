/* SAMD21G18A on the MKR1000: 256 KiB flash, of which the first 8 KiB hold the
   SAM-BA bootloader, and 32 KiB RAM. */
MEMORY
{
  FLASH (rx) : ORIGIN = 0x00000000 + 8K, LENGTH = 256K - 8K
  RAM (xrw)  : ORIGIN = 0x20000000, LENGTH = 32K
}
