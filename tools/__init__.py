"""Developer tools that are not part of the library: the renderer of the result blocks of
README.md and docs/results.md (readme.py) and sampling/README.md's option table
(sampler_options.py)."""
