/* QEMU mps2-an386 (ARM MPS2 with the AN386 Cortex-M4F image): 4 MiB SSRAM1 at 0x0 holds the
   code and the vector table (standing in for flash), 4 MiB SSRAM2/3 at 0x20000000 the data. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
