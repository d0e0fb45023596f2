"""missions.first_setpoint_ms: submission to the first setpoint every vehicle accepted.

Revision ID: 0002
Revises: 0001
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("missions", sa.Column("first_setpoint_ms", sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("missions") as batch:
        batch.drop_column("first_setpoint_ms")
