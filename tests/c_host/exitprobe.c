/* Exit probe: a host dlopens it after loading the FMUs, so that the dynamic linker runs
   its ELF destructor in _dl_fini after the FMU binaries' (glibc 2.36 finalizes objects
   loaded later after those loaded earlier, when no dependency says otherwise; a library
   preloaded with LD_PRELOAD would run before them). The destructor then takes free chunks
   out of glibc's bins by allocating every small and medium size ROUNDS times. malloc
   checks each chunk's list links when it takes the chunk off a list, so a free list
   corrupted earlier in the exit (a write into a freed chunk) aborts here, every time,
   instead of "now and then" at whatever free happens to touch it. */
#include <stdlib.h>
#include <unistd.h>

#ifndef ROUNDS
#define ROUNDS 8
#endif

__attribute__((destructor)) static void exitprobe(void)
{
    for (int round = 0; round < ROUNDS; round++)
        for (size_t n = 8; n <= 8192; n += 8)
            if (malloc(n) == NULL)
                _exit(99);
    static const char ok[] = "exitprobe: heap walked cleanly\n";
    if (write(2, ok, sizeof ok - 1) < 0)
        _exit(98);
}
