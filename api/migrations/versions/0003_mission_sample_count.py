"""missions.sample_count: kept by the flush, so a GET does not count the samples.

Existing rows get 0 (the server default); their counts are filled from the samples table.

Revision ID: 0003
Revises: 0002
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("missions", sa.Column("sample_count", sa.Integer(), nullable=False, server_default="0"))
    op.execute("UPDATE missions SET sample_count = "
               "(SELECT COUNT(*) FROM samples WHERE samples.mission_id = missions.id)")


def downgrade() -> None:
    with op.batch_alter_table("missions") as batch:
        batch.drop_column("sample_count")
