"""param_originals: vehicle parameters as they were before a mission changed them.

Revision ID: 0004
Revises: 0003
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "param_originals",
        sa.Column("sysid", sa.Integer(), primary_key=True),
        sa.Column("component", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(16), primary_key=True),
        sa.Column("value", sa.Float(), nullable=False),
        sa.Column("param_type", sa.Integer(), nullable=False),
        sa.Column("saved_at", sa.DateTime(timezone=True), nullable=False),
    )


def downgrade() -> None:
    op.drop_table("param_originals")
