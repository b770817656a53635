/* QEMU netduinoplus2 (STM32F405): 1 MB flash at 0x08000000; of its SRAM the 128 KB that a
 * real STM32F405 has (SRAM1 112 KB + SRAM2 16 KB, RM0090 2.3). */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}
