"""The learning station: EM-teacher datasets (``dataset``), supervised training of the paper's GCN
(``training``) and the DAgger loop of ``gnn`` (``dagger``). It reaches the run station only
through ``bench.runner``'s entry points (executors, trial jobs) and the shared floor."""
