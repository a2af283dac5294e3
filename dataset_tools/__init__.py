"""The `limt-dataset` command: record-play, convert-calvin, filter, relabel, info, push."""
