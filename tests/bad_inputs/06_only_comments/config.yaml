# nothing configured yet

