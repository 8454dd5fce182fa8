"""Jobs: one module per user-facing job; the only layer that reads and writes files.

Each job takes its job record and a loaded :class:`~pipeline.config.Config`,
maps the pure stages over its inputs, and writes its results atomically
(:mod:`pipeline.storage`) under the names of :mod:`pipeline.jobs.layout`.
"""
