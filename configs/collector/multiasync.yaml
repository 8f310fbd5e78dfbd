# torchrl's MultiAsyncCollector: each batch comes from whichever worker finished first (its
# policy may be one step behind: the collection is not reproducible step for step).
kind: multiasync
num_workers: 2
