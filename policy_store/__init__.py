"""The policy store: versioned, immutable, SQL-indexed policies with aliases, lineage and audit.

Owns the entities, the schema and its migrations, the artifact formats (safetensors, verified on
every load), the network specs and every inference forward of them (:mod:`policy_store.networks`),
the world a version was trained in (:mod:`policy_store.worlds`), and the `coexist store` /
`coexist token` commands. It is the base of the project: it imports neither ``service`` nor ``trainer``
(.importlinter), except that its CLI builds an environment by name to register its spec.
"""
