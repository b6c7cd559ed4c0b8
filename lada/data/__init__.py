"""Data: RLDS (TFRecord) read/write, OXE standardisation, Parquet frames and torch datasets."""
