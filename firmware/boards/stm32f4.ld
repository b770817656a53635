/*
 * Linker script of the STM32F4 images. The image's memory.ld (found on the -L path)
 * defines FLASH and RAM. Flash: the vector table at its start (the boot alias at 0),
 * code, read-only data, the initial values of .data. RAM: .data, .bss, then the stack
 * down from the end of RAM; at least STACK_SIZE bytes are kept free for it.
 */
INCLUDE memory.ld

STACK_SIZE = 8K;
ENTRY(reset_handler)

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH

    .text : {
        *(.text .text.*)
        *(.rodata .rodata.*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH

    _sidata = LOADADDR(.data);
    .data : {
        . = ALIGN(4);
        _sdata = .;
        *(.data .data.*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH

    .bss (NOLOAD) : {
        . = ALIGN(4);
        _sbss = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM

    _estack = ORIGIN(RAM) + LENGTH(RAM);
    ASSERT(_ebss + STACK_SIZE <= _estack, "no room for the stack")
}
