"""The deterministic sample stream of a training and its loader.

Step s of a run with batch B on W ranks takes stream positions s B W ... (s + 1) B W - 1, rank r
the slice r B ... (r + 1) B - 1 of them; a task's dataset maps a stream position to a sample
deterministically, so a resumed run (which starts the stream at its checkpoint's step) sees the
samples an uninterrupted run would have seen.
"""

from __future__ import annotations

import queue
import threading

import torch


class StepBatchSampler(torch.utils.data.Sampler):
    """Batches of stream positions for steps [start, stop): step s, rank r of W takes positions
    s B W + r B ... s B W + (r + 1) B - 1."""

    def __init__(self, batch_size: int, start: int, stop: int, rank: int = 0, world: int = 1):
        self.B, self.start, self.stop, self.rank, self.world = batch_size, start, stop, rank, world

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __iter__(self):
        for s in range(self.start, self.stop):
            first = (s * self.world + self.rank) * self.B
            yield list(range(first, first + self.B))


def _worker_init(_worker_id: int) -> None:
    import cv2

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


class ThreadPrefetcher:
    """Iterates ``loader`` in a background thread, ``depth`` batches ahead: in-process loading
    (numpy and torch release the GIL in their kernels) overlapped with the training step."""

    def __init__(self, loader, depth: int = 2):
        self.loader, self.depth = loader, depth

    def __len__(self) -> int:
        return len(self.loader)

    def __iter__(self):
        q: queue.Queue = queue.Queue(maxsize=self.depth)
        stop = threading.Event()
        done = object()

        def work() -> None:
            try:
                for item in self.loader:
                    while not stop.is_set():
                        try:
                            q.put(item, timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    if stop.is_set():
                        return
                q.put(done)
            except BaseException as err:  # handed to the consumer, raised there
                q.put(err)

        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        try:
            while True:
                item = q.get()
                if item is done:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()


def make_loader(ds, data, batch_size: int, start: int, stop: int, rank: int = 0, world: int = 1):
    """The batches of steps [start, stop) of this rank from a dataset whose ``__getitems__``
    returns a stacked batch (a dict of tensors). ``data``: the config's data section
    (``workers``: worker processes, 0 = prepared in a background thread of this process;
    ``prefetch``: batches each worker prepares ahead)."""
    kw = {}
    if data.workers > 0:
        # Workers are spawned, not forked: a fork of a process whose OpenMP / OpenCV thread pools
        # have run can deadlock in the child (seen here as a hang on the second loader of a process).
        kw = {"num_workers": data.workers, "prefetch_factor": data.prefetch, "persistent_workers": False,
              "worker_init_fn": _worker_init, "multiprocessing_context": "spawn"}
    loader = torch.utils.data.DataLoader(ds, batch_sampler=StepBatchSampler(batch_size, start, stop, rank, world),
                                         collate_fn=_stacked, **kw)
    return loader if data.workers > 0 else ThreadPrefetcher(loader)


def _stacked(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The collate function of :func:`make_loader`: the dataset's ``__getitems__`` already stacks."""
    return batch
