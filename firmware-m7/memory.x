/* qemu-system-arm -machine mps2-an500 (Cortex-M7): 4 MiB of SSRAM at 0 (the code, read-only data
   and the weights, as flash would hold them) and 4 MiB at 0x20000000 (data, bss, stack). */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
