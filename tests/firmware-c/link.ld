/* qemu's mps2-an500 (Cortex-M7) and mps2-an386 (Cortex-M4): 4 MiB of code memory at 0x0 and
   4 MiB of SRAM at 0x20000000, as tests/firmware/memory.x. The vector table comes first in
   flash; the stack starts at the top of RAM and grows down towards .bss. */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 4M
}

ENTRY(Reset_Handler)
_estack = ORIGIN(RAM) + LENGTH(RAM);

SECTIONS
{
  .isr_vector : { KEEP(*(.isr_vector)) } > FLASH

  .text : { *(.text .text.*) } > FLASH

  /* The model blob and the test image (main.c's .incbin) have sections of their own so the
     size table can tell them from the other constants. */
  .rodata.model : { KEEP(*(.rodata.model)) } > FLASH
  .rodata.image : { KEEP(*(.rodata.image)) } > FLASH
  .rodata : { *(.rodata .rodata.*) } > FLASH

  .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH

  .data : ALIGN(8)
  {
    _sdata = .;
    *(.data .data.*)
    . = ALIGN(8);
    _edata = .;
  } > RAM AT > FLASH
  _sidata = LOADADDR(.data);

  .bss (NOLOAD) : ALIGN(8)
  {
    _sbss = .;
    *(.bss .bss.* COMMON)
    . = ALIGN(8);
    _ebss = .;
  } > RAM

  /DISCARD/ : { *(.ARM.attributes.discard) }
}
