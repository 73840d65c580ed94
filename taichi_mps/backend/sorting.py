"""Parallel counting sort with the serial sort's result (GPU code paths of the neighbour grids).

``parallel_counting_sort`` sorts the items i < n with key[i] >= 0 by key, and within a key by index i,
which is exactly what a serial counting sort visiting the items in index order gives: the cell lists,
and every sum taken over them in list order, are the same to the bit on either path
(tests/test_gpu_paths.py). Every pass is a parallel loop that runs on any arch (Taichi 1.7's
``ti.algorithms.PrefixSumExecutor`` is CUDA/Vulkan only, so the prefix sum is a blocked scan here).
"""
import taichi as ti

SCAN_CHUNK = 64   # keys per chunk of the blocked prefix sum


def scan_blocks(num_keys: int) -> int:
    """Size of the chunk-total buffer the sort needs for ``num_keys`` keys."""
    return num_keys // SCAN_CHUNK + 2


@ti.func
def parallel_counting_sort(n: ti.template(), key: ti.template(), num_keys: ti.template(), count: ti.template(),
                           start: ti.template(), out: ti.template(), scan_block: ti.template()):
    """Counting sort in five parallel passes: atomic counts; blocked exclusive scan (each chunk of
    SCAN_CHUNK keys summed by one thread, a short serial scan of the ~num_keys / SCAN_CHUNK chunk
    totals, the chunk offsets added in parallel); scatter to atomic slots; then each key's run
    insertion-sorted by index (runs are short: ~10 particles per search cell), which restores the
    serial order. On exit start[k] .. start[k + 1] is key k's run in ``out`` and count[k] its length."""
    nb = ti.static((num_keys + SCAN_CHUNK - 1) // SCAN_CHUNK)
    for c in range(num_keys):
        count[c] = 0
    for i in range(n):
        if key[i] >= 0:
            ti.atomic_add(count[key[i]], 1)
    for b in range(nb):   # inclusive scan inside each chunk, written one slot on: start[c + 1]
        s = 0
        for c in range(b * SCAN_CHUNK, ti.min((b + 1) * SCAN_CHUNK, num_keys)):
            s += count[c]
            start[c + 1] = s
        scan_block[b] = s
    ti.loop_config(serialize=True)
    for _ in range(1):   # exclusive scan of the chunk totals
        s = 0
        for b in range(nb):
            t = scan_block[b]
            scan_block[b] = s
            s += t
        start[0] = 0
    for c in range(num_keys):
        start[c + 1] += scan_block[c // SCAN_CHUNK]
        count[c] = 0
    for i in range(n):
        k = key[i]
        if k >= 0:
            out[start[k] + ti.atomic_add(count[k], 1)] = i
    for c in range(num_keys):   # insertion sort of key c's run by index
        a = start[c]
        for q in range(a + 1, start[c + 1]):
            v = out[q]
            r = q
            while r > a:   # (Taichi's `and` does not short-circuit: out[r - 1] is read only when r > a)
                if out[r - 1] > v:
                    out[r] = out[r - 1]
                    r -= 1
                else:
                    break
            out[r] = v
