/* Shared between the consolidation sources; not part of the API. */
#pragma once
#include <stddef.h>
#include <stdint.h>

/* threads <= 0: one per online CPU; capped at RSD_CONSOLIDATE_MAX_THREADS. */
int rsd__threads_resolve(int threads);

/* Runs fn on n_jobs job structs (job i at jobs + i·job_size), jobs 1.. on new threads and
 * job 0 on the caller, then joins them. A thread that cannot be created runs its job on
 * the caller instead, so the result never depends on thread creation. */
void rsd__parallel_run(void *(*fn)(void *), void *jobs, size_t job_size, int n_jobs);

/* Checks width, height and n against the library limits; -EINVAL when out of range. */
int rsd__check_shape(int width, int height);
