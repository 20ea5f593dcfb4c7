"""The zoo: pretrained policies shipped with lapp, usable wherever a run is (``zoo:NAME``).

An entry is a folder laid out as a run with one complete checkpoint, so ``eval``, ``play``, ``export``,
``compare`` and ``train --init-from`` read it as they read any run (``entries.ZooRun``)::

    card.toml                   what it is, how it was trained, its evaluation, the claim CI checks, and the
                                sha256 of every other file of the entry
    spec.toml                   the training run's resolved spec (the entry does not follow tasks/ as it changes)
    prompts/<task>.md           the prompt template that spec names
    eval.json                   `lapp eval --json` of the shipped policy file
    latest                      the checkpoint's name, as in a run
    checkpoints/<N>/policy.pt   actor and critic state dicts (observation normalisers inside them), no optimizer
    checkpoints/<N>/meta.json   iterations, env steps, the file list

Entries are made by ``lapp zoo add`` (``add.add_entry``), never by hand: the card's numbers come from the run
and from evaluating the written file.  The card is TOML: the format of the task files, read by the standard
library, and checked field by field when loaded (the claim and the hashes are data the code acts on).
"""

PREFIX = "zoo:"
