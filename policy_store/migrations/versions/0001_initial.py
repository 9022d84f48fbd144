"""The initial schema: environments, policies, versions, lineage, aliases, audit events.

Revision ID: 0001
Revises:
Create Date: 2026-12-12
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

Id = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
Stamp = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "environments",
        sa.Column("id", Id, primary_key=True),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("observation_shapes", sa.JSON(), nullable=False),
        sa.Column("action_count", sa.Integer(), nullable=False),
        sa.Column("goals", sa.JSON(), nullable=False),
        sa.Column("options", sa.JSON(), nullable=False),
        sa.Column("created_at", Stamp, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_environments"),
        sa.UniqueConstraint("name", name="uq_environments_name"),
    )
    op.create_table(
        "policies",
        sa.Column("id", Id, primary_key=True),
        sa.Column("environment_id", Id, nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("goal", sa.String(255), nullable=False),
        sa.Column("created_at", Stamp, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_policies"),
        sa.ForeignKeyConstraint(
            ["environment_id"], ["environments.id"], name="fk_policies_environment_id_environments"
        ),
        sa.UniqueConstraint(
            "environment_id", "kind", "goal", name="uq_policies_environment_id_kind_goal"
        ),
    )
    op.create_table(
        "versions",
        sa.Column("id", Id, primary_key=True),
        sa.Column("policy_id", Id, nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("digest", sa.String(64), nullable=False),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column("spec", sa.JSON(), nullable=False),
        sa.Column("metadata", sa.JSON(), nullable=False),
        sa.Column("registered_by", sa.String(255), nullable=False),
        sa.Column("registered_at", Stamp, nullable=False),
        sa.Column("deprecated_at", Stamp, nullable=True),
        sa.Column("deprecated_by", sa.String(255), nullable=True),
        sa.Column("deprecation_reason", sa.Text(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_versions"),
        sa.ForeignKeyConstraint(["policy_id"], ["policies.id"], name="fk_versions_policy_id_policies"),
        sa.UniqueConstraint("policy_id", "number", name="uq_versions_policy_id_number"),
    )
    op.create_index("ix_versions_digest", "versions", ["digest"])
    op.create_index("ix_versions_registered_by", "versions", ["registered_by"])
    op.create_table(
        "lineage",
        sa.Column("id", Id, primary_key=True),
        sa.Column("version_id", Id, nullable=False),
        sa.Column("parent_version_id", Id, nullable=False),
        sa.Column("relation", sa.String(32), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_lineage"),
        sa.ForeignKeyConstraint(["version_id"], ["versions.id"], name="fk_lineage_version_id_versions"),
        sa.ForeignKeyConstraint(
            ["parent_version_id"], ["versions.id"], name="fk_lineage_parent_version_id_versions"
        ),
        sa.UniqueConstraint(
            "version_id", "parent_version_id", name="uq_lineage_version_id_parent_version_id"
        ),
    )
    op.create_index("ix_lineage_version_id", "lineage", ["version_id"])
    op.create_index("ix_lineage_parent_version_id", "lineage", ["parent_version_id"])
    op.create_table(
        "aliases",
        sa.Column("id", Id, primary_key=True),
        sa.Column("policy_id", Id, nullable=False),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("version_id", Id, nullable=False),
        sa.Column("updated_at", Stamp, nullable=False),
        sa.Column("updated_by", sa.String(255), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_aliases"),
        sa.ForeignKeyConstraint(["policy_id"], ["policies.id"], name="fk_aliases_policy_id_policies"),
        sa.ForeignKeyConstraint(["version_id"], ["versions.id"], name="fk_aliases_version_id_versions"),
        sa.UniqueConstraint("policy_id", "name", name="uq_aliases_policy_id_name"),
    )
    op.create_index("ix_aliases_version_id", "aliases", ["version_id"])
    op.create_table(
        "audit_events",
        sa.Column("id", Id, primary_key=True),
        sa.Column("at", Stamp, nullable=False),
        sa.Column("actor", sa.String(255), nullable=False),
        sa.Column("action", sa.String(64), nullable=False),
        sa.Column("subject", sa.String(512), nullable=False),
        sa.Column("from_version", sa.Integer(), nullable=True),
        sa.Column("to_version", sa.Integer(), nullable=True),
        sa.Column("details", sa.JSON(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_audit_events"),
    )
    op.create_index("ix_audit_events_at", "audit_events", ["at"])
    op.create_index("ix_audit_events_action", "audit_events", ["action"])
    op.create_index("ix_audit_events_subject", "audit_events", ["subject"])


def downgrade() -> None:
    for table in ("audit_events", "aliases", "lineage", "versions", "policies", "environments"):
        op.drop_table(table)
