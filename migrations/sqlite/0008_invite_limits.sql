-- An invite link makes at most this many annotator accounts (issue 23: one link without a
-- worker id made 300 accounts in 1.3 s). Links made before get the default.
ALTER TABLE invites ADD COLUMN max_accounts BIGINT NOT NULL DEFAULT 500;
