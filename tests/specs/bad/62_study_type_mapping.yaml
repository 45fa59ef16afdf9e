# expect: 2 study.type
study: {type: {fig4_manipulators: 1}}
