/* STM32H743 (RM0433 §2.3.2, the memory map). Where each part of the firmware lives, and why:
 *
 * FLASH   0x08000000  2 MiB  code, .rodata (the 69 KB model blob, read in place: FORMAT.md §2
 *                            needs no alignment) and .data's load image.
 * DTCM    0x20000000  128 KiB the CPU's zero-wait-state RAM, not reachable by DMA1/DMA2. Split:
 *   STACK 0x20000000   80 KiB the stack, at the bottom of DTCM, growing down towards
 *                            0x1FFFFFFF: an overflow faults (no RAM below) instead of silently
 *                            overwriting .bss. tests/firmware/MODELS.md paints 55,972 B for the
 *                            whole qemu firmware with this model at 160×120 (an 18 KiB
 *                            filter-widening buffer of the engine included); 80 KiB is that plus
 *                            46 % for the HAL's interrupt frames and executor.
 *   RAM   0x20014000   48 KiB .data, .bss (the engine's prepared tables, 14,928 B, read on
 *                            every conv row: the fastest RAM) and the executor's task.
 * AXISRAM 0x24000000  512 KiB the engine's scratch (287,480 B: does not fit DTCM), the DCMI
 *                            frame (RGB565, DMA1 writes it: DMA1/2 reach AXI SRAM but not DTCM),
 *                            which the engine reads in place. NOLOAD: zeroed by main.
 * SRAM1   0x30000000  128 KiB D2 SRAMs, free (a second frame buffer would go here). Not used: the
 * SRAM2   0x30020000  128 KiB HAL leaves their RCC_AHB2ENR clock bits as it finds them, and AXI
 * SRAM3   0x30040000   32 KiB SRAM holds everything with room to spare.
 *
 * tools/scripts/stm32h743-size.sh sums the ELF's sections per region into SIZE.md. */
MEMORY
{
  FLASH   : ORIGIN = 0x08000000, LENGTH = 2M
  STACK   : ORIGIN = 0x20000000, LENGTH = 80K
  RAM     : ORIGIN = 0x20014000, LENGTH = 48K
  AXISRAM : ORIGIN = 0x24000000, LENGTH = 512K
  SRAM1   : ORIGIN = 0x30000000, LENGTH = 128K
  SRAM2   : ORIGIN = 0x30020000, LENGTH = 128K
  SRAM3   : ORIGIN = 0x30040000, LENGTH = 32K
}

/* The stack's top is the end of its region; cortex-m-rt would otherwise put it at the end of
   RAM, above .bss. */
_stack_start = ORIGIN(STACK) + LENGTH(STACK);
_stack_end = ORIGIN(STACK);

SECTIONS
{
  /* `#[link_section = ".axisram.*"]` statics. 32-byte aligned: the Cortex-M7's D-cache line,
     so the frame buffer's cache maintenance touches no neighbour. */
  .axisram (NOLOAD) : ALIGN(32)
  {
    *(.axisram .axisram.*);
    . = ALIGN(32);
  } > AXISRAM
  .sram1 (NOLOAD) : ALIGN(32)
  {
    *(.sram1 .sram1.*);
    . = ALIGN(32);
  } > SRAM1
} INSERT AFTER .uninit;
