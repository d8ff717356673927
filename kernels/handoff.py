# The CPU's split launches (pbf_warp.launch): the threads of a launch take its range in chunks from one shared
# counter and call the kernel's compiled entry point for each, in native code, so that handing a launch to a
# worker thread takes neither the GIL nor a wake-up from the operating system. Waking a blocked thread costs this
# project's 2-core VM 0.1-0.3 ms, some 20 times a substep, and every Python step between a worker's wake-up and its
# kernel waits for the GIL; a worker that polls a flag in native code sees it within a microsecond. The chunks also
# balance the threads: one that runs slower (a busy core) takes fewer. CPU only, and x86-64 only (pbf_warp.launch
# publishes the descriptor with plain stores, which x86-64 keeps in order): nothing here is built for CUDA.
#
# The launch descriptor is an int64 array that pbf_warp.launch writes (the D_* constants below name its words). A
# launch is published by writing the chunk counter first (its epoch in the upper 32 bits, the next chunk in the
# lower), which closes the last launch's counter to anyone late, then its words, then the epoch word; a thread
# takes chunk c by a compare-and-swap of the counter from c to c + 1, and only
# while the counter holds this launch's epoch and c is below the chunk count, so that a thread late to a launch that
# the others have finished neither runs a chunk of the next one with the previous one's words nor takes one of its
# chunks away (a fetch-and-add did: the next launch then waited forever for the chunk it had lost). A thread
# copies a launch's arguments only once it holds one of its chunks (before that the launch may have ended and its
# argument structs been freed), and the words it read before are then the launch's own: they are rewritten only
# after the launch has ended, which it cannot before that chunk has. (With the words written before the counter, a
# worker late from an earlier launch took chunks of the next one, whose words it read, while the counter still
# held the earlier epoch: chunks ran twice and a launch returned before one of them had finished.)

import warp as wp

# The descriptor's words, by index (pbf_warp.launch writes them; the snippet below reads them by these names), and
# the sizes of the argument struct and launch bounds that a thread copies
D_EPOCH, D_ENTRY, D_ARGS, D_ARGS_SIZE, D_OFFSET_POS, D_BOUNDS, D_BOUNDS_SIZE, D_SHAPE_POS, D_SIZE_POS = range(9)
D_N, D_CHUNK, D_CHUNKS, D_COUNTER, D_FINISHED, D_STOP = range(9, 15)
D_COUNTS = 16  # the chunks each thread ran, one word a thread from here (the calling thread first)
ARGS_MAX, BOUNDS_MAX = 4096, 64  # [bytes]
_NAMES = ("D_EPOCH", "D_ENTRY", "D_ARGS", "D_ARGS_SIZE", "D_OFFSET_POS", "D_BOUNDS", "D_BOUNDS_SIZE", "D_SHAPE_POS",
          "D_SIZE_POS", "D_N", "D_CHUNK", "D_CHUNKS", "D_COUNTER", "D_FINISHED", "D_STOP", "D_COUNTS", "ARGS_MAX",
          "BOUNDS_MAX")

_HANDOFF = "".join(f"constexpr int64_t {k} = {globals()[k]};\n" for k in _NAMES) + r"""
int64_t* d = (int64_t*)desc.data;
auto pause = []() {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#endif
};
// run chunks of launch `e` until none is left; the descriptor's words were written before e was published
auto work = [&](int64_t e, int64_t slot) {
    typedef void (*entry_t)(void*, void*);
    const entry_t entry = (entry_t)(size_t)d[D_ENTRY];
    const int64_t args_size = d[D_ARGS_SIZE], offset_pos = d[D_OFFSET_POS], bounds_size = d[D_BOUNDS_SIZE];
    const int64_t shape_pos = d[D_SHAPE_POS], size_pos = d[D_SIZE_POS];
    const int64_t n = d[D_N], chunk = d[D_CHUNK], chunks = d[D_CHUNKS];
    alignas(16) unsigned char args[ARGS_MAX];
    alignas(16) unsigned char bounds[BOUNDS_MAX];
    if (args_size > (int64_t)sizeof(args) || bounds_size > (int64_t)sizeof(bounds)) return;
    bool copied = false;  // the launch's arguments, copied once this thread holds one of its chunks
    int32_t base = 0;
    for (;;) {
        // take the next chunk only while the counter is still this launch's: a thread late to a launch that the
        // others have finished must not advance the next launch's counter (it would skip one of its chunks)
        int64_t c = __atomic_load_n(&d[D_COUNTER], __ATOMIC_ACQUIRE);
        int64_t k = c & 0xffffffff;
        while ((c >> 32) == e && k < chunks &&
               !__atomic_compare_exchange_n(&d[D_COUNTER], &c, c + 1, false, __ATOMIC_ACQ_REL, __ATOMIC_ACQUIRE))
            k = c & 0xffffffff;
        if ((c >> 32) != e || k >= chunks) return;
        if (!copied) {  // only now: the launch cannot end before this chunk does, so its structs are still there
            memcpy(args, (const void*)(size_t)d[D_ARGS], (size_t)args_size);
            memcpy(bounds, (const void*)(size_t)d[D_BOUNDS], (size_t)bounds_size);
            base = *(int32_t*)(args + offset_pos);
            copied = true;
        }
        const int64_t first = k * chunk;
        const int64_t count = (n - first < chunk) ? (n - first) : chunk;
        *(int32_t*)(args + offset_pos) = base + (int32_t)first;
        *(uint32_t*)(bounds + shape_pos) = (uint32_t)count;
        *(size_t*)(bounds + size_pos) = (size_t)count;
        entry(bounds, args);
        // the chunks this thread ran (diagnostics), counted before the chunk is marked done, so that a caller that
        // sees the launch finished sees every count
        __atomic_fetch_add(&d[D_COUNTS + slot], (int64_t)1, __ATOMIC_RELAXED);
        __atomic_fetch_add(&d[D_FINISHED], (int64_t)1, __ATOMIC_ACQ_REL);
    }
};
if (mode == 0) {  // the calling thread: the launch it just published, then wait for the chunks the others took
    const int64_t e = __atomic_load_n(&d[D_EPOCH], __ATOMIC_ACQUIRE);
    work(e, 0);
    const int64_t chunks = d[D_CHUNKS];
    while (__atomic_load_n(&d[D_FINISHED], __ATOMIC_ACQUIRE) < chunks) pause();
    return e;
}
// a worker: serve every launch published after `seen` until `polls` polls find none, or until stopped (-1)
int64_t idle = 0;
for (;;) {
    if (__atomic_load_n(&d[D_STOP], __ATOMIC_ACQUIRE) != 0) return -1;
    const int64_t e = __atomic_load_n(&d[D_EPOCH], __ATOMIC_ACQUIRE);
    if (e != seen) {
        work(e, slot);
        seen = e;
        idle = 0;
        continue;
    }
    pause();
    if (++idle >= polls) return seen;
}
"""


@wp.func_native(_HANDOFF)
def handoff(desc: wp.array(dtype=wp.int64), mode: int, seen: wp.int64, polls: int, slot: int) -> wp.int64: ...


@wp.kernel(module="unique", enable_backward=False)
def run_split(desc: wp.array(dtype=wp.int64), mode: int, seen: wp.int64, polls: int, slot: int,
              result: wp.array(dtype=wp.int64)):
    """mode 0: run chunks of the launch the calling thread published and return once every chunk is done; mode 1:
    a worker's loop, serving launches until `polls` polls find none after `seen` (result[slot]: the last epoch
    served, -1 when stopped). Each thread counts the chunks it ran in desc[D_COUNTS + slot] (slot 0: the calling
    thread)."""
    result[slot] = handoff(desc, mode, seen, polls, slot)
