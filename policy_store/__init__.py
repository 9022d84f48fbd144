"""The policy store: versioned, immutable, SQL-indexed policies with aliases, lineage and audit."""
